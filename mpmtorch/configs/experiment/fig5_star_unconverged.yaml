# @package _global_
# python3 -m mpmtorch.app.morph experiment=fig5_star_unconverged
# Report Fig. 5 (left): genus 4 -> a star of equal area, stopped after 3 temporal iterations (stop_reason:
# max_iterations); compare fig5_star_converged, the same problem run to convergence.
# full quality: sim=medium optim.max_iterations=3
defaults:
  - override /scene: holes4
  - override /target: star
  - override /loss: grid_mass
  - override /optim: algorithm1
scene:
  body:
    size: [0.57, 0.57]
    hole_ratio: 0.3
target:
  region:
    size: [0.7, 0.7]
optim:
  max_iterations: 3
run_name: fig5_star_unconverged
