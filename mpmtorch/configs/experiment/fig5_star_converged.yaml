# @package _global_
# python3 -m mpmtorch.app.morph experiment=fig5_star_converged
# Report Fig. 5 (right): genus 4 -> a star of equal area run to convergence as §5.3 defines it: until a whole
# temporal iteration finds no sufficient decrease at any control step (stop_reason: converged). The line search
# tries 4 step sizes (0.5 down to 0.0625 of a normalized step): with the default 8 halvings, a 32-cell run still
# found a decrease somewhere after 174 iterations (loss 8.2e-4, falling 0.1% per iteration), too long for here.
# Compare fig5_star_unconverged (3 iterations): measured, a sharper star (IoU 0.954 vs 0.749) and less, thinner mass
# outside the star (3.5% at 0.42 of the rest density vs 14.6% at 0.71) -- but that "outside" is mostly the 3-iteration
# body not yet in shape. Neither run detaches mass (detached_mass_fraction 0); at sim=medium a 90-iteration run
# ejects a thin spray (0.57% at 0.07 of the rest density), the 3-iteration one none: README "Fig. 5's ejected mass".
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
  max_iterations: 300  # a cap; measured: converged after 31 iterations (690 s on the loaded 2-core machine)
run_name: fig5_star_converged
