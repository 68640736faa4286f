# @package _global_
# python3 -m mpmtorch.app.morph experiment=fig4_genus2_to_4
# Report Fig. 4: a change of genus, 2 -> 4 holes, with the grid-mass loss and the penalty grid (§7.2: nodes where the
# target is empty weigh 10x), which opens the new holes instead of leaving thin mass in them (plain grid mass, 40
# iterations: the two new holes stayed low-density dimples). Shapes of equal area (0.62 and 0.70 wide).
# The target's holes are 0.3 of its radius (3.5 cells across on the 32-cell grid): the library's default holes are
# narrower than the B-spline's reach there, so even a perfect result would render them as low-density dimples.
# full quality: sim=medium optim.max_iterations=200
defaults:
  - override /scene: holes2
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
run_name: fig4_genus2_to_4
