# The voxels of side `voxel` holding a point of a 3D point-cloud file (PLY, CSV, XYZ, NPY or NPZ), the cloud first
# centred at `center` and scaled to longest side `size` (null: as in the file). Pass e.g. target.region.path=cloud.ply
defaults:
  - /schema/shape/cloud@_here_
  - _self_
_target_: mpmtorch.shapes.meshes.cloud_solid
shape: cloud
path: ???
voxel: 0.03
center: [0.5, 0.5, 0.5]
size: 0.5
