# @package _global_
# python3 -m mpmtorch.app.morph experiment=material_squash
# Report §6.4: a disk dropped on the floor under gravity should land as a flat slab; the material control (E, nu per
# particle, every 25 steps) softens it so that it squashes. Compare controls=[F] and controls=[F,material]:
# README "Beyond F".
# full quality: sim=medium sim.steps=300 optim.max_iterations=60
defaults:
  - override /scene: disk
  - override /target: disk
  - override /optim: algorithm1
  - override /shape@target.region: rectangle
scene:
  body:
    center: [0.5, 0.3]
    size: [0.3, 0.3]
target:
  region:
    center: [0.5, 0.15]
    size: [0.6, 0.1]
sim:
  gravity: [0.0, -9.8]
  steps: 150
controls: [material]
material_control:
  stride: 25
  max_log_ratio: 1.0
optim:
  max_iterations: 10
run_name: material_squash
