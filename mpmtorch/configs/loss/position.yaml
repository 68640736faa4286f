# A position loss against a one-to-one target (target.kind=body, e.g. target=scaled_body); no grid-mass term.
grid_mass:
  weight: 0.0
position:
  _target_: mpmtorch.control.losses.PositionLoss
  _partial_: true
  weight: 1.0
