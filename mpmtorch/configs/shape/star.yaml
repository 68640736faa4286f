# A star with `points` tips; inner radius = inner_ratio x outer radius.
defaults:
  - /schema/shape/star@_here_
  - _self_
_target_: mpmtorch.shapes.primitives.star
shape: star
center: [0.5, 0.5]
size: [0.6, 0.6]
points: 5
inner_ratio: 0.45
