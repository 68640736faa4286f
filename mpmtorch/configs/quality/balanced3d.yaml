# @package _global_
# quality=balanced3d: a 3D preset (sets sim.dim=3: use it with a 3D scene and target, e.g. experiment=sphere_to_torus3d).
# MEASURED
# measured: PENDING
sim:
  dim: 3
  gravity: [0.0, 0.0, 0.0]
  n_cells: 24
  cfl: 0.5
  steps: 45
scene:
  ppc: 8
target:
  ppc: 8
control:
  stride: 9
optim:
  max_iterations: 20
  tol: 1.0e-3  # the old name of early_stop_rel_tol: a relative-decrease early stop (stop_reason: early_stop)
