defaults:
  - /schema/material/neo_hookean@_here_
  - _self_
_target_: mpmtorch.physics.materials.NeoHookean
E: 100.0  # per particle (Young's modulus)
nu: 0.3   # per particle (Poisson ratio)
