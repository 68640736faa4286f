# @package _global_
# python3 -m mpmtorch.app.morph experiment=fig3_jump
# Report Fig. 3 (right): a disk resting on the floor jumps under gravity to a copy of itself higher up (position loss).
# full quality: sim=medium sim.steps=300 optim.max_iterations=30
defaults:
  - override /scene: disk
  - override /target: scaled_body
  - override /loss: position
  - override /optim: algorithm1
scene:
  body:
    center: [0.5, 0.25]
    size: [0.3, 0.3]
target:
  offset: [0.0, 0.2]
sim:
  gravity: [0.0, -9.8]
  steps: 150
logging:
  # The report's Fig. 3 pictures: each particle the ellipse of its F (red) with its target point (green).
  render: [ellipses, mass]
run_name: fig3_jump
