# A ball of `radius` about `center` (world units; 3D: needs a 3D simulation, sim=small3d).
defaults:
  - /schema/shape/sphere@_here_
  - _self_
_target_: mpmtorch.shapes.solids.sphere
shape: sphere
center: [0.5, 0.5, 0.5]
radius: 0.2
