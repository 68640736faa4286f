# A 3D target region (capsule; needs sim.dim=3, e.g. sim=small3d).
defaults:
  - /shape@region: capsule
  - _self_
ppc: 8
offset: [0.0, 0.0, 0.0]
