# A body that is a saved particle set (scene.body only): an npz written by mpmtorch, e.g. a run's final.npz.
#   mpmtorch-morph shape@scene.body=file scene.body.path=outputs/morph/final.npz
defaults:
  - /schema/shape/file@_here_
  - _self_
_target_: mpmtorch.shapes.pointcloud_io.load_particles
shape: file
path: ???
