# St. Venant-Kirchhoff, a torch-stress material (mpmtorch/physics/materials_stvk.py): the README's worked example
# of adding a material. Young's modulus and Poisson ratio are per particle (they go to the particles).
defaults:
  - /schema/material/stvk@_here_
  - _self_
_target_: mpmtorch.physics.materials_stvk.StVenantKirchhoff
E: 100.0
nu: 0.3
