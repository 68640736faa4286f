# @package _global_
# python3 -m mpmtorch.app.morph experiment=painting
# Report §6.5: a painting whose paint moves to form another painting. The particles carry the colours of
# painting_a.png (red / green / blue bands in a disk); the grid-mass loss and the colour grid loss pull them into
# painting_b.png (blue | red | green stripes in a square). Compare loss.color.weight=0: README "Beyond F".
# full quality: sim=medium optim.max_iterations=60
defaults:
  - override /scene: image
  - override /target: image
  - override /loss: grid_mass
  - override /optim: algorithm1
scene:
  color: true
  body:
    path: ${mpmtorch_data:painting_a.png}
    size: [0.5, 0.5]
target:
  region:
    path: ${mpmtorch_data:painting_b.png}
    size: [0.5, 0.5]
loss:
  color:  # the colour grid loss beside the grid-mass loss
    weight: 1.0
    penalty: 1.0
optim:
  max_iterations: 10
run_name: painting
