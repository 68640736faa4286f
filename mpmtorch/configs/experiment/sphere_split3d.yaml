# @package _global_
# python3 -m mpmtorch.app.morph experiment=sphere_split3d
# Issue #11, a topology change in 3D (report Fig. 1 carried to 3D): one sphere tears into two half-spheres moved
# 0.16 apart along x, of the same total mass. The penalty grid keeps mass off the empty target nodes between them.
# full quality: quality=final3d (32^3, 60 steps, 40 iterations)
defaults:
  - override /sim: small3d
  - override /quality: balanced3d  # 24^3, 45 steps, 20 iterations; quality=draft3d / final3d from the command line
  - override /scene: sphere
  - override /target: split_sphere
  - override /loss: penalty_grid
  - override /optim: algorithm1
logging:
  render: [mass, points]
run_name: sphere_split3d
