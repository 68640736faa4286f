# A medium 3D simulation: 32 cells per axis, 64 steps (~8,000 particles for scene=sphere).
dim: 3
n_cells: 32
steps: 64
dt: null
cfl: 0.5
gravity: [0.0, 0.0, 0.0]
