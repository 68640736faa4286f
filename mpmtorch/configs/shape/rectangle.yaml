# An axis-aligned rectangle `size` = (width, height); equal sides make a square.
defaults:
  - /schema/shape/rectangle@_here_
  - _self_
_target_: mpmtorch.shapes.primitives.rectangle
shape: rectangle
center: [0.5, 0.5]
size: [0.5, 0.25]
