# @package _global_
# quality=balanced3d: the 3D experiments' default (experiment=*3d): 24^3 cells, 45 steps at CFL 0.5, 5 control times,
# 20 iterations (the target's own particles: IoU 0.87).
# Measured on experiment=sphere_to_torus3d (logging=quiet, sim.threads=1; commit 8aab6f7) on the shared 2-core
# machine at load ~7.5: 86.1 s per run (the optimization; 94.1 s the whole command), N = 2,608, 20 iterations
# (max_iterations), peak RSS 606 MB; loss 1.471 -> 0.0800, IoU 0.580 (3D voxels), 24.8% of the
# mass outside the torus, 9.1% of the grid mass on empty target nodes.
# measured: loss=0.0800 iou=0.580 ejected=0.248 wall_s=86.1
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
