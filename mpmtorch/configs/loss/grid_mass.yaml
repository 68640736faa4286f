# The grid-mass loss alone (report §6.1).
grid_mass:
  _target_: mpmtorch.control.losses.GridMassLoss
  _partial_: true
  weight: 1.0
  penalty: 1.0
  target_refine: 1
