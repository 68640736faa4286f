# Report §7.2: nodes where the target is empty weigh `penalty` times more.
grid_mass:
  _target_: mpmtorch.control.losses.GridMassLoss
  _partial_: true
  weight: 1.0
  penalty: 10.0
  target_refine: 1
