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
  max_iterations: 150  # per stage, a cap
# Measured (loaded 2-core machine, 3284 s): stage 1 converged after 34 iterations (IoU 0.937); stage 2 starts from a
# body still moving apart (loss 0.62) and hit the cap (150, IoU 0.872); stage 3 converged after 141 (IoU 0.873) and
# holds the halves, with 15% of the mass scattered around them.
  step_size: 1.0
run_name: fig6_heart_chain
