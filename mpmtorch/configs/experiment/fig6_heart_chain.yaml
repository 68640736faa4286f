# @package _global_
# python3 -m mpmtorch.app.morph experiment=fig6_heart_chain
# Report Fig. 6 / §5.4, extending an animation: three chained optimizations toward the SAME target (a heart split in
# two halves 0.2 apart), each from the previous one's final state and each run to convergence (§5.3). One horizon is
# too short to get there, the second breaks the heart apart, the third sustains the split shape.
# full quality: sim=medium optim.max_trials=8 optim.max_iterations=1000
defaults:
  - override /scene: heart
  - override /target: heart
  - override /loss: grid_mass
  - override /optim: algorithm1
target:
  region:
    split_gap: 0.2
chain: 3
optim:
  max_trials: 4
  max_iterations: 150  # per stage, a cap (measured: stage 1 converged after 34; stage 2 ran past 109)
  step_size: 1.0
run_name: fig6_heart_chain
