# The grid-mass loss plus the colour grid loss (report §6.5: P2G of colour-weighted mass against an image target's
# colours); needs scene.color=true (particles carry the body picture's colours) and target=image.
grid_mass:
  _target_: mpmtorch.control.losses.GridMassLoss
  _partial_: true
  weight: 1.0
  penalty: 1.0
  target_refine: 1
color:
  _target_: mpmtorch.control.losses.ColorGridLoss
  _partial_: true
  weight: 1.0
  penalty: 1.0
  target_refine: 1
