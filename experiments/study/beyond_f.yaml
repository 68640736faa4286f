# The beyond-F knobs of issue 14 in the speed-accuracy study, read by scripts/study_speed_accuracy.py:
#
#   python3 scripts/study_speed_accuracy.py --settings experiments/study/beyond_f.yaml   # ~15 min on 2 quiet cores
#   python3 scripts/study_speed_accuracy.py --settings experiments/study/beyond_f.yaml --only ot
#
# One-at-a-time variations around each of four named experiments (each a scene: times normalize, and the Pareto
# front is drawn, within one scene), at their 32-cell, 10-iteration settings, one thread, logging off:
#   ot      experiment=ot_disk_to_star: OT re-matching interval and exact vs Sinkhorn matching (§6.1)
#   refine  experiment=refine_target_detail: target_refine at 4 and 16 particles per cell (§6.2)
#   stiff   experiment=stiff_penalties: the velocity and deformation penalty weights (§6.3)
#   squash  experiment=material_squash controls=[F,material]: Algorithm 1's per-kind step and the material
#           control's step_scale (§6.4)
title: "Speed-accuracy study: the beyond-F knobs (issue 14)"
description: >
  Each scene's base is its named experiment as shipped (mpmtorch/configs/experiment/), except squash, which
  optimizes F and the material control together. Quality: `ref IoU` against each scene's own target; for the
  stiff body the final velocity (kinetic energy, ½Σm|v|²) and deformation (½Σ|F−I|²) terms say whether it arrives
  at rest. A penalty weight of 1e-9 keeps a term in the report while leaving it out of the optimization.
out_name: beyond_f
runs_dir: /tmp/mpmtorch_study/beyond_f
reference:
  n_cells: 64
  ppc: 4
  render_px: 128
default_repeats: 1

scenes:
  ot: [experiment=ot_disk_to_star, logging=quiet, sim.threads=1, output_root=/tmp/mpmtorch_study, overwrite=true,
       logging.image_every=1000000, logging.frames_every=1000000]
  refine: [experiment=refine_target_detail, logging=quiet, sim.threads=1, output_root=/tmp/mpmtorch_study,
           overwrite=true, logging.image_every=1000000, logging.frames_every=1000000]
  stiff: [experiment=stiff_penalties, logging=quiet, sim.threads=1, output_root=/tmp/mpmtorch_study, overwrite=true,
          logging.image_every=1000000, logging.frames_every=1000000]
  squash: [experiment=material_squash, "controls=[F,material]", logging=quiet, sim.threads=1,
           output_root=/tmp/mpmtorch_study, overwrite=true, logging.image_every=1000000, logging.frames_every=1000000]

settings:
  - {name: ot.base, scene: ot, axis: base, overrides: []}
  - {name: ot.rematch=0, scene: ot, axis: rematch_every, overrides: [loss.ot_position.rematch_every=0]}
  - {name: ot.rematch=1, scene: ot, axis: rematch_every, overrides: [loss.ot_position.rematch_every=1]}
  - {name: ot.rematch=2, scene: ot, axis: rematch_every, overrides: [loss.ot_position.rematch_every=2]}
  - {name: ot.sinkhorn, scene: ot, axis: method, overrides: [loss.ot_position.method=sinkhorn]}
  - {name: ot.sinkhorn_reg=0.05, scene: ot, axis: method, overrides: [loss.ot_position.method=sinkhorn,
                                                                       loss.ot_position.reg=0.05]}
  - {name: ot.iters=20, scene: ot, axis: iterations, overrides: [optim.max_iterations=20]}

  - {name: refine.base_k=4, scene: refine, axis: base, overrides: []}
  - {name: refine.k=1, scene: refine, axis: target_refine, overrides: [loss.grid_mass.target_refine=1]}
  - {name: refine.k=2, scene: refine, axis: target_refine, overrides: [loss.grid_mass.target_refine=2]}
  - {name: refine.k=1_ppc=16, scene: refine, axis: target_refine_ppc16,
     overrides: [scene.ppc=16, loss.grid_mass.target_refine=1]}
  - {name: refine.k=4_ppc=16, scene: refine, axis: target_refine_ppc16, overrides: [scene.ppc=16]}

  - {name: stiff.base, scene: stiff, axis: base, overrides: []}
  - {name: stiff.no_penalties, scene: stiff, axis: penalties,
     overrides: [loss.velocity.weight=1e-9, loss.deformation.weight=1e-9]}
  - {name: stiff.vel=0.1, scene: stiff, axis: penalties, overrides: [loss.velocity.weight=0.1]}
  - {name: stiff.vel=10, scene: stiff, axis: penalties, overrides: [loss.velocity.weight=10]}
  - {name: stiff.def=0.1, scene: stiff, axis: penalties, overrides: [loss.deformation.weight=0.1]}

  - {name: squash.base_per_kind, scene: squash, axis: base, overrides: []}
  - {name: squash.one_norm, scene: squash, axis: normalize_per_kind, overrides: [optim.normalize_per_kind=false]}
  - {name: squash.material_scale=0.25, scene: squash, axis: step_scale,
     overrides: [material_control.step_scale=0.25]}
  - {name: squash.F_only, scene: squash, axis: controls, overrides: ["controls=[F]"]}
