# Stomakhin et al. 2013: singular values of F_E clamped to [1 - theta_c, 1 + theta_s], hardening exp(hardening (1 - Jp)).
defaults:
  - /schema/material/snow@_here_
  - _self_
_target_: mpmtorch.physics.materials.Snow
E: 140.0  # per particle
nu: 0.2   # per particle
theta_c: 0.025
theta_s: 0.0075
hardening: 10.0
