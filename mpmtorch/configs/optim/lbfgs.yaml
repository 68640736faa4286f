# All controls at once with torch.optim.LBFGS (strong-Wolfe line search).
defaults:
  - /schema/optim/joint@_here_
  - _self_
_target_: mpmtorch.control.solvers.JointOptimizer
algorithm: lbfgs
max_iterations: 20
lr: 0.5
tol: 1.0e-4
patience: 5
