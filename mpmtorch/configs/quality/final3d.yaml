# @package _global_
# quality=final3d: 32^3 cells, 60 steps at CFL 0.5, 5 control times, 40 iterations (the target's own particles: IoU
# 0.94); still improving at 40.
# Measured on experiment=sphere_to_torus3d (logging=quiet, sim.threads=1; commit 8aab6f7) on the shared 2-core
# machine at load ~7.5: 497 s per run (the optimization; 508.3 s the whole command), N = 6,272, 40 iterations
# (max_iterations), peak RSS 961 MB; loss 1.447 -> 0.0468, IoU 0.744 (3D voxels), 18.0% of the
# mass outside the torus, 10.2% of the grid mass on empty target nodes.
# measured: loss=0.0468 iou=0.744 ejected=0.180 wall_s=497
sim:
  dim: 3
  gravity: [0.0, 0.0, 0.0]
  n_cells: 32
  cfl: 0.5
  steps: 60
scene:
  ppc: 8
target:
  ppc: 8
control:
  stride: 12
optim:
  max_iterations: 40
  tol: 1.0e-3  # the old name of early_stop_rel_tol: a relative-decrease early stop (stop_reason: early_stop)
