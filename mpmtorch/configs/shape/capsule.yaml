# The points within `radius` of the segment from `a` to `b` (3D).
defaults:
  - /schema/shape/capsule@_here_
  - _self_
_target_: mpmtorch.shapes.solids.capsule
shape: capsule
a: [0.35, 0.5, 0.5]
b: [0.65, 0.5, 0.5]
radius: 0.1
