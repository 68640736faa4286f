# @package _global_
# python3 -m mpmtorch.app.morph experiment=ot_disk_to_star
# Report §6.1: a position loss toward a star sampled on the lattice (a different point count from the disk's
# particles), matched by optimal transport and re-matched every 5 iterations. The one-to-one position loss cannot take
# this target (target.kind=body only reaches copies of the disk). Compare loss.ot_position.method=sinkhorn and
# loss.ot_position.rematch_every=0: README "Beyond F".
# full quality: sim=medium optim.max_iterations=60
defaults:
  - override /scene: disk
  - override /target: star
  - override /loss: ot_position
  - override /optim: algorithm1
target:
  region:
    size: [0.6, 0.6]
  ppc: 2
optim:
  max_iterations: 10
run_name: ot_disk_to_star
