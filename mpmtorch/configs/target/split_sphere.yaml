# A sphere (r = 0.18, the mass of scene=sphere) broken in two: cut by the plane x = 0.5 and its halves moved
# split_gap apart along x (3D: one body -> two).
defaults:
  - /shape@region: sphere
  - _self_
region:
  radius: 0.18
  split_gap: 0.16
ppc: 8
offset: [0.0, 0.0, 0.0]
