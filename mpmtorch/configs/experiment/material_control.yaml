# @package _global_
# python3 -m mpmtorch.app.morph experiment=material_control
# Report §6.4: disk -> ring with F and material-parameter (E, nu) controls optimized together. Compare the F-only run
# (controls=[F]) and the material-only run (controls=[material]): README "Beyond F".
# full quality: sim=medium optim.max_iterations=60
defaults:
  - override /scene: disk
  - override /target: ring
  - override /optim: algorithm1
controls: [F, material]
material_control:
  stride: 10
  max_log_ratio: 1.0
optim:
  max_iterations: 10
run_name: material_control
