# A disk with `holes` circular holes (genus `holes`), evenly arranged.
defaults:
  - /schema/shape/holes@_here_
  - _self_
_target_: mpmtorch.shapes.primitives.disk_with_holes
shape: holes
center: [0.5, 0.5]
size: [0.5, 0.5]
holes: 2
