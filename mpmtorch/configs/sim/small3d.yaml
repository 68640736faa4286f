# A small 3D simulation: the unit cube with 24 cells per axis, 45 steps at the CFL time step (about the physical time
# of sim=small). A 3D body of ~3,000 particles: a few seconds per Algorithm 1 iteration on 2 cores (sim.threads=1).
dim: 3
n_cells: 24
steps: 45
dt: null
cfl: 0.5
gravity: [0.0, 0.0, 0.0]
