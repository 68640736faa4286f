# @package _global_
# python3 -m mpmtorch.app.morph experiment=fig4_genus1_to_4
# Report Fig. 4: a change of genus, a ring (1 hole) -> 4 holes, with the grid-mass loss and the penalty grid (empty
# target nodes weigh 10x, so the new holes open; see fig4_genus2_to_4). Shapes of equal area; the
# target's holes are 0.3 of its radius so that they can read as open holes on the 32-cell grid (see fig4_genus2_to_4).
# full quality: sim=medium optim.max_iterations=200
defaults:
  - override /scene: ring
  - override /target: holes4
  - override /loss: penalty_grid
  - override /optim: algorithm1
scene:
  body:
    size: [0.62, 0.62]
target:
  region:
    size: [0.7, 0.7]
    hole_ratio: 0.3
optim:
  max_iterations: 50
  step_size: 1.0
run_name: fig4_genus1_to_4
