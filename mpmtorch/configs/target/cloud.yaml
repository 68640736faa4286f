# A 3D target region (cloud; needs sim.dim=3, e.g. sim=small3d).
defaults:
  - /shape@region: cloud
  - _self_
ppc: 8
offset: [0.0, 0.0, 0.0]
