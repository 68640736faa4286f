# The grid loss of mass distributions (m / sum m against m^ / sum m^, report §6.6): for a mass control, or a target
# whose points weigh different amounts (target.mass_from_image=true). No plain grid-mass term.
grid_mass:
  weight: 0.0
density:
  _target_: mpmtorch.control.losses.DensityLoss
  _partial_: true
  weight: 1.0
  penalty: 1.0
  target_refine: 1
