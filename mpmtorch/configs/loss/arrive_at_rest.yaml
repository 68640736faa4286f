# The grid-mass loss plus the report's §6.3 penalties on the final state: kinetic energy (velocity) and
# sum |F - I|^2 (deformation), so the body arrives at rest and unstrained.
grid_mass:
  _target_: mpmtorch.control.losses.GridMassLoss
  _partial_: true
  weight: 1.0
  penalty: 1.0
  target_refine: 1
velocity:
  _target_: mpmtorch.control.losses.VelocityPenalty
  _partial_: true
  weight: 1.0
deformation:
  _target_: mpmtorch.control.losses.DeformationPenalty
  _partial_: true
  weight: 0.01
