# A 3D body (sphere; needs sim.dim=3, e.g. sim=small3d): the shape is an option of the `shape` group.
defaults:
  - /shape@body: sphere
  - _self_
ppc: 8  # 2 x 2 x 2 per cell
body:
  radius: 0.18
velocity: [0.0, 0.0, 0.0]
