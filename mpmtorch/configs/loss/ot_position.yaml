# A position loss against any target point cloud (a region sampled on the lattice, a different particle count),
# matched by optimal transport (report §6.1): exact (POT ot.emd) up to exact_max points, entropic (ot.sinkhorn) above;
# rematch_every=k re-matches against the final state every k iterations (0: once at the start). No grid-mass term.
grid_mass:
  weight: 0.0
ot_position:
  _target_: mpmtorch.control.losses.OTPositionLoss
  _partial_: true
  weight: 1.0
  method: auto
  reg: 0.01
  rematch_every: 5
  exact_max: 2000
