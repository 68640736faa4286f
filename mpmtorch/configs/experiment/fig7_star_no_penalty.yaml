# @package _global_
# python3 -m mpmtorch.app.morph experiment=fig7_star_no_penalty
# Report Fig. 7 / §7.2: the penalty grid off (loss.grid_mass.penalty=1).
# The report's genus-4 body (holes 0.3 of its radius) holds 1.65x the star's mass: the excess spreads thin around
# the star; compare fig7_star_penalty.
# full quality: sim=medium optim.max_iterations=100
defaults:
  - override /scene: holes4
  - override /target: star
  - override /loss: grid_mass
  - override /optim: algorithm1
scene:
  body:
    size: [0.625, 0.625]
    hole_ratio: 0.3
optim:
  max_iterations: 20
run_name: fig7_star_no_penalty
