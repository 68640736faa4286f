# @package _global_
# python3 -m mpmtorch.app.morph experiment=mass_heavy
# Report §6.6: a uniform disk makes heavy regions. The target is heavy_disk.png with each target point weighing its
# pixel's ink (two black blobs weigh ~1.9x the grey disk); the loss compares mass distributions (loss=density); F
# and per-particle mass controls (softmax: the total mass is kept) are optimized together. Compare controls=[F]:
# README "Beyond F".
# full quality: sim=medium optim.max_iterations=60
defaults:
  - override /scene: disk
  - override /target: image
  - override /loss: density
  - override /optim: algorithm1
scene:
  body:
    size: [0.5, 0.5]
target:
  region:
    path: ${mpmtorch_data:heavy_disk.png}
    size: [0.5, 0.5]
  mass_from_image: true
controls: [F, mass]
optim:
  max_iterations: 10
run_name: mass_heavy
