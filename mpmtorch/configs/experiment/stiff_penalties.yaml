# @package _global_
# python3 -m mpmtorch.app.morph experiment=stiff_penalties
# Report §6.3: a body 10x stiffer than the default (E = 1000) morphs disk -> star with the velocity and deformation
# penalties on the final state, so it arrives at rest and unstrained. Compare loss=grid_mass (no penalties):
# README "Beyond F".
# full quality: sim=medium optim.max_iterations=60 (measured: IoU 0.971, kinetic energy 1.8e-4, ~12 min loaded)
defaults:
  - override /scene: disk
  - override /target: star
  - override /loss: arrive_at_rest
  - override /optim: algorithm1
material:
  E: 1000.0
optim:
  max_iterations: 10
run_name: stiff_penalties
