# All controls at once with torch.optim.Adam.
defaults:
  - /schema/optim/joint@_here_
  - _self_
_target_: mpmtorch.control.solvers.JointOptimizer
algorithm: adam
max_iterations: 40
lr: 0.05
tol: 1.0e-4
patience: 5
