# @package _global_
# quality=final: a render at the report's resolution (64 cells, N = 2,056), 6 control times, optimized until
# Algorithm 1 stops improving (relative decrease < tol, the early stop). Measured by
# scripts/study_speed_accuracy.py on disk -> ring (docs/study/speed_accuracy.md), 1 thread of a shared 2-core
# AMD EPYC, torch 2.13.0 CPU, logging off, commit 8b5600b (extension built 2026-12-13 15:21 UTC):
# 24.4 s per run (median of 3; 23x the base setting measured beside it), early stop (relative decrease < 1e-3, measured under the old name tol) at 52 iterations, peak RSS
# 287 MB; loss 0.7672 -> 0.0242, IoU 0.928, 1.6% of the mass outside the ring: the best of the study on the common
# 64-cell reference (ref loss 0.024 against 0.042 or more for every 32-cell setting; ref IoU 0.928, base 0.896).
# measured: loss=0.0242 iou=0.928 ejected=0.016 wall_s=24.4
sim:
  n_cells: 64
  cfl: 0.6  # not 1: at 0.7 and above the speeds the optimized controls create trip the dt guard
  steps: 100
scene:
  ppc: 4
target:
  ppc: 4
control:
  stride: 17
optim:
  max_iterations: 60
  tol: 1.0e-3  # the old name of early_stop_rel_tol: a relative-decrease early stop (stop_reason: early_stop)
