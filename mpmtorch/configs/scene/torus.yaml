# A 3D body (torus; needs sim.dim=3, e.g. sim=small3d): the shape is an option of the `shape` group.
defaults:
  - /shape@body: torus
  - _self_
ppc: 8  # 2 x 2 x 2 per cell
velocity: [0.0, 0.0, 0.0]
