# The inside of a closed triangle mesh file (PLY, OBJ, STL, ... read by trimesh), its bounding box centred at `center`
# with longest side `size`, voxelized with voxel_res voxels along that side (3D). Default: the shipped blob
# (mpmtorch/data/blob.ply, made by scripts/make_blob_mesh.py); pass another with scene.body.source=/path/to/mesh.stl
defaults:
  - /schema/shape/mesh@_here_
  - _self_
_target_: mpmtorch.shapes.meshes.mesh_solid
shape: mesh
source: ${mpmtorch_data:blob.ply}
center: [0.5, 0.5, 0.5]
size: 0.5
voxel_res: 64
