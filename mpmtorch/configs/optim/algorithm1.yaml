# The report's Algorithm 1: per control step, gradient descent with a backtracking (Armijo) line search.
defaults:
  - /schema/optim/algorithm1@_here_
  - _self_
_target_: mpmtorch.control.solvers.Algorithm1
algorithm: algorithm1
max_iterations: 10
step_size: 0.5
normalized: true
# Several control kinds (controls=[F,mass], [F,material]): each kind's gradient normalized on its own, so each moves
# by step_size (times its step_scale) in its own parametrization; false: one norm over all (the largest dominates).
normalize_per_kind: true
shrink: 0.5
max_trials: 8
# Runs to convergence (report §5.3: a temporal iteration in which no control step finds a sufficient decrease) or
# max_iterations; early_stop_rel_tol (e.g. 1.0e-3) also stops when an iteration lowers the loss by less than that.
early_stop_rel_tol: null
