defaults:
  - /schema/shape/heart@_here_
  - _self_
_target_: mpmtorch.shapes.primitives.heart
shape: heart
center: [0.5, 0.5]
size: [0.45, 0.45]
