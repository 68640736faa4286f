# @package _global_
# quality=draft: a quick look at whether the target is reachable; the same problem as `balanced` (32 cells, ppc 4,
# 6 control times, the base's physical horizon) with a quarter of its iterations. Measured by
# scripts/study_speed_accuracy.py on disk -> ring (docs/study/speed_accuracy.md), 1 thread of a shared 2-core
# AMD EPYC, torch 2.13.0 CPU, logging off, commit 8b5600b (extension built 2026-12-13 15:21 UTC):
# 0.35 s per run (median of 3; 0.32x the base setting measured beside it), N = 524, 5 iterations, peak RSS 262 MB;
# loss 0.7053 -> 0.0396, IoU 0.874, 6.1% of the mass outside the ring.
# measured: loss=0.0396 iou=0.874 ejected=0.061 wall_s=0.35
# tests/test_presets.py reruns this preset and checks loss, IoU and ejected mass against the line above.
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
  max_iterations: 5
  tol: 1.0e-3  # the old name of early_stop_rel_tol: a relative-decrease early stop (stop_reason: early_stop)
