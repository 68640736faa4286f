# A 3D target region (mesh; needs sim.dim=3, e.g. sim=small3d).
defaults:
  - /shape@region: mesh
  - _self_
ppc: 8
offset: [0.0, 0.0, 0.0]
