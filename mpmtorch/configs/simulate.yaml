# mpmtorch-simulate: forward simulation of a scene, with or without saved controls.
defaults:
  - simulate_schema
  - scene: disk
  - material: fixed_corotated
  - sim: small
  - control: add
  - logging: default
  - _self_
  - simulate_experiment: null

hydra:
  # The app writes .hydra/{config,hydra,overrides}.yaml itself, once its checks have passed (mpmtorch.app.rundir):
  # Hydra's own copy would rewrite those of a run the app then refuses.
  output_subdir: null
  run:
    dir: ${output_root}/${run_name}
  sweep:
    dir: ${output_root}/multirun/${run_name}
    subdir: ${hydra.job.num}
  job:
    name: simulate
    chdir: false
