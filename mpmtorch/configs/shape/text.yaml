# The letters of `string`, fit into the box `size` (aspect kept).
defaults:
  - /schema/shape/text@_here_
  - _self_
_target_: mpmtorch.shapes.primitives.text
shape: text
string: MPM
center: [0.5, 0.5]
size: [0.8, 0.3]
