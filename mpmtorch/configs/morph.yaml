# mpmtorch-morph: optimize deformation-gradient controls so a body morphs into a target shape.
# The defaults list is the table of contents; each group has one file per option.
defaults:
  - morph_schema
  - scene: disk
  - target: ring
  - material: fixed_corotated
  - sim: small
  - control: add
  - loss: grid_mass
  - optim: algorithm1
  - logging: default
  - _self_
  - quality: null
  - experiment: null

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
    name: morph
    chdir: false
