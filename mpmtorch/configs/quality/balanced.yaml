# @package _global_
# quality=balanced: the draft's problem with 4x the iterations. On a 32-cell grid the IoU saturates near 0.90 after
# 5-10 iterations; the extra iterations pull the ejected mass back in (6.1% -> 0.8%). Measured by
# scripts/study_speed_accuracy.py on disk -> ring (docs/study/speed_accuracy.md), 1 thread of a shared 2-core
# AMD EPYC, torch 2.13.0 CPU, logging off, commit 8b5600b (extension built 2026-12-13 15:21 UTC):
# 1.83 s per run (median of 3; 2.1x the base setting measured beside it), N = 524, 20 iterations (tol not reached),
# peak RSS 263 MB; loss 0.7053 -> 0.0170, IoU 0.897, 0.8% of the mass outside the ring.
# measured: loss=0.0170 iou=0.897 ejected=0.008 wall_s=1.83
sim:
  n_cells: 32
  cfl: 0.6  # not 1: at 0.7 and above the speeds the optimized controls create trip the dt guard
  steps: 50
scene:
  ppc: 4
target:
  ppc: 4
control:
  stride: 9
optim:
  max_iterations: 20
  tol: 1.0e-3  # the old name of early_stop_rel_tol: a relative-decrease early stop (stop_reason: early_stop)
