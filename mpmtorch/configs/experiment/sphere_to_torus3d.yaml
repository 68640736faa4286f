# @package _global_
# python3 -m mpmtorch.app.morph experiment=sphere_to_torus3d
# Issue #11, a change of genus in 3D: a sphere (r = 0.18) opens into a standing torus (R = 0.2, r = 0.08, the hole
# along z, facing the front view) of about its volume (0.0244 vs 0.0253). 24^3 grid, ~2,900 particles.
# full quality: quality=final3d (32^3, 60 steps, 40 iterations)
defaults:
  - override /sim: small3d
  - override /quality: balanced3d  # 24^3, 45 steps, 20 iterations; quality=draft3d / final3d from the command line
  - override /scene: sphere
  - override /target: torus
  - override /optim: algorithm1
logging:
  render: [mass, points]
run_name: sphere_to_torus3d
