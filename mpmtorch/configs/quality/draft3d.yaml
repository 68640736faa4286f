# @package _global_
# quality=draft3d: a 3D preset (sets sim.dim=3: use it with a 3D scene and target, e.g. experiment=sphere_to_torus3d).
# MEASURED
# measured: PENDING
sim:
  dim: 3
  gravity: [0.0, 0.0, 0.0]
  n_cells: 16
  cfl: 0.6
  steps: 25
scene:
  ppc: 8
target:
  ppc: 8
control:
  stride: 5
optim:
  max_iterations: 5
  tol: 1.0e-3  # the old name of early_stop_rel_tol: a relative-decrease early stop (stop_reason: early_stop)
