# A solid circular cylinder along `axis` (3D).
defaults:
  - /schema/shape/cylinder@_here_
  - _self_
_target_: mpmtorch.shapes.solids.cylinder
shape: cylinder
center: [0.5, 0.5, 0.5]
radius: 0.15
height: 0.3
axis: z
