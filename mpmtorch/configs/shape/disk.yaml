# A disk of diameter `size` centred at `center` (world units).
defaults:
  - /schema/shape/disk@_here_
  - _self_
_target_: mpmtorch.shapes.primitives.disk
shape: disk
center: [0.5, 0.5]
size: [0.4, 0.4]
