# @package _global_
# python3 -m mpmtorch.app.morph experiment=fig5_star_converged
# Report Fig. 5 (right): genus 4 -> a star of equal area run to convergence as §5.3 defines it: until a whole
# temporal iteration finds no sufficient decrease at any control step (stop_reason: converged). The line search
# tries 4 step sizes (0.5 down to 0.0625 of a normalized step): with the default 8 halvings, a 32-cell run still
# found a decrease somewhere after 174 iterations (loss 8.2e-4, falling 0.1% per iteration), too long for here.
# Compare fig5_star_unconverged (3 iterations): a sharper star, more but lower-density ejected mass.
# full quality: sim=medium optim.max_trials=8 optim.max_iterations=2000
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
  max_trials: 4
  max_iterations: 300  # a cap that convergence reaches first
run_name: fig5_star_converged
