# An axis-aligned box of edge lengths `size` about `center` (3D).
defaults:
  - /schema/shape/box@_here_
  - _self_
_target_: mpmtorch.shapes.solids.box
shape: box
center: [0.5, 0.5, 0.5]
size: [0.3, 0.3, 0.3]
