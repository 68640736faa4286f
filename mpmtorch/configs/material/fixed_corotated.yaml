defaults:
  - /schema/material/fixed_corotated@_here_
  - _self_
_target_: mpmtorch.physics.materials.FixedCorotated
E: 100.0  # per particle (Young's modulus)
nu: 0.3   # per particle (Poisson ratio)
