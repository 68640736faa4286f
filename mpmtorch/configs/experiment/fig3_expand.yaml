# @package _global_
# python3 -m mpmtorch.app.morph experiment=fig3_expand
# Report Fig. 3 (left): a disk expands to a 1.4x larger copy of itself, no gravity, position loss (one-to-one target).
# full quality: sim=medium optim.max_iterations=60
defaults:
  - override /scene: disk
  - override /target: scaled_body
  - override /loss: position
  - override /optim: algorithm1
target:
  scale: 1.4
logging:
  # The report's Fig. 3 pictures: each particle the ellipse of its F (red) with its target point (green).
  render: [ellipses, mass]
run_name: fig3_expand
