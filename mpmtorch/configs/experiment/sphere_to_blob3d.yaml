# @package _global_
# python3 -m mpmtorch.app.morph experiment=sphere_to_blob3d
# Issue #11, a target from a mesh file: a sphere grows the ears and snout of the blob mesh shipped with mpmtorch
# (mpmtorch/data/blob.ply, made by scripts/make_blob_mesh.py), scaled to a longest side of 0.47 so it holds about the
# sphere's volume (0.0247 vs 0.0244), voxelized at 64 voxels along that side.
# full quality: quality=final3d (32^3, 60 steps, 40 iterations)
defaults:
  - override /sim: small3d
  - override /quality: balanced3d  # 24^3, 45 steps, 20 iterations; quality=draft3d / final3d from the command line
  - override /scene: sphere
  - override /target: mesh
  - override /optim: algorithm1
target:
  region:
    size: 0.47
logging:
  render: [mass, points]
run_name: sphere_to_blob3d
