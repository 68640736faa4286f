# @package _global_
# quality=draft3d: a quick look at whether the target is reachable: 16^3 cells, 25 steps at CFL 0.6, 5 control
# times, 5 iterations. Coarse for the torus's tube (r = 0.08 is 1.3 cells): the target's own particles score IoU 0.65.
# Measured on experiment=sphere_to_torus3d (logging=quiet, sim.threads=1; commit 8aab6f7) on the shared 2-core
# machine at load ~7.5: 3.8 s per run (the optimization; 10.8 s the whole command), N = 840, 5 iterations
# (max_iterations), peak RSS 348 MB; loss 1.467 -> 0.360, IoU 0.152 (3D voxels), 49.5% of the
# mass outside the torus, 8.0% of the grid mass on empty target nodes.
# tests/test_presets.py reruns this preset and checks loss, IoU and ejected mass against the line below.
# measured: loss=0.360 iou=0.152 ejected=0.495 wall_s=3.8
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
