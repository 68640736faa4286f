# @package _global_
# python3 -m mpmtorch.app.morph experiment=refine_target_detail
# Report §6.2: a thin seven-pointed star on the 32-cell simulation grid, the grid-mass loss on a 4x finer target grid
# with the target sampled at that grid's density (so the thin points are in the target). Compare
# loss.grid_mass.target_refine=1: README "Beyond F".
# full quality: sim=medium optim.max_iterations=60
defaults:
  - override /scene: disk
  - override /target: star
  - override /loss: grid_mass
  - override /optim: algorithm1
target:
  region:
    size: [0.7, 0.7]
    points: 7
    inner_ratio: 0.3
loss:
  grid_mass:
    target_refine: 4
optim:
  max_iterations: 10
run_name: refine_target_detail
