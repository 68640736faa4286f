"""The peer benchmark's problem, stated once for every implementation, and mpmtorch's side of it.

2D scene (:func:`build_scene`): the lattice disk of mpmtorch.bench.scenes (radius 0.15 at (0.5, 0.5), 4 particles
per cell, density 1, vol = dx^2 / 4) on Grid.square(n_cells) (n_cells + 1 nodes per axis, node i at i dx),
fixed-corotated with E = 1e3, nu = 0.2, quadratic MLS-MPM, gravity (0, -9.8), slip walls 3 nodes thick on every
side, dt = 1e-4, T steps, mass threshold 1e-9 x the particle mass (mpmtorch's default). The body starts at rest with
F = I; an add-mode control U [N, 2, 2] acts at step 0 (F <- F + U; U = diag(0.1, -0.1) for every particle, so the
body oscillates). Loss: GridMassLoss without normalization or penalty, 1/2 sum_i (m_i - m^_i)^2, m the mass-only
P2G of the final positions on the simulation grid and m^ the same P2G of the disk moved by (0.05, 0). The gradient
is dL/dU [N, 2, 2].

3D scene (:func:`build_scene_3d`), the same problem one dimension up: a lattice ball of radius 0.15 at
(0.5, 0.5, 0.5) sampled by mpmtorch.shapes.sample_points_3d (8 particles per cell, 2 per axis at spacing dx / 2,
points at (i + 1/2) dx / 2; density 1, vol = dx^3 / 8) on Grid.cube(n_cells), gravity (0, -9.8, 0), slip walls 3
nodes thick on all six faces, U = diag(0.1, -0.1, 0) [N, 3, 3], the target the same ball moved by (0.05, 0, 0);
everything else as in 2D. Particles: 3,648 on a 32-cell grid, 12,568 on 48, 29,464 on 64 (16 cells: 480).

Every implementation receives a :class:`PeerScene` (float64 numpy arrays) and returns the loss and dL/dU, so the
agreement check compares like with like. The physics conventions (mpmtorch/ops/reference.py), D = 2 or 3:
  per step  tau = 2 mu (F - R) F^T + lam (J - 1) J I (R the closest rotation, det R = +1; lam (J - 1) J I is
            lam (J - 1) cof(F) F^T), A = m C - dt vol D^-1 tau with D^-1 = 4 / dx^2, P2G scatters w m and
            w (m v + A (x_i - x_p)); grid: v = mom / m + dt g where m > threshold, else 0; slip walls zero the
            velocity component into the wall on nodes i < 3 or i >= res - 3; G2P v' = sum w v_i,
            C' = D^-1 sum w v_i (x_i - x_p)^T; x' = x + dt v', F' = (I + dt C') F.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ...control.controls import ControlSchedule
from ...control.losses import GridMassLoss
from ...physics.grid import Grid, Walls
from ...physics.materials import FixedCorotated, lame_parameters
from ...physics.particles import Particles
from ...physics.simulator import Simulator
from ...shapes.solids import sample_points_3d, sphere
from ..scenes import DISK_RADIUS, disk_particles, disk_points

E, NU = 1e3, 0.2
DT = 1e-4
GRAVITY = (0.0, -9.8)
WALL_BAND = 3
CONTROL = ((0.1, 0.0), (0.0, -0.1))
TARGET_SHIFT = (0.05, 0.0)
# The 3D scene: the 2D disk's radius, so a 64-cell ball (~29k particles) is still a CPU-sized problem.
BALL_RADIUS = DISK_RADIUS
BALL_CENTER = (0.5, 0.5, 0.5)
BALL_PARTICLES_PER_CELL = 8
GRAVITY_3D = (0.0, -9.8, 0.0)
CONTROL_3D = ((0.1, 0.0, 0.0), (0.0, -0.1, 0.0), (0.0, 0.0, 0.0))
TARGET_SHIFT_3D = (0.05, 0.0, 0.0)
# Grid nodes lighter than this fraction of a particle mass are empty (mpmtorch's default ratio, passed explicitly
# to every implementation so all divide by the same nodes).
MASS_THRESHOLD_RATIO = 1e-9


@dataclass(frozen=True)
class PeerScene:
    """What every implementation simulates, in D = 2 or 3 dimensions. Arrays are float64 numpy; node (i, j[, k]) is
    at (i dx, j dx[, k dx])."""

    n_cells: int
    steps: int
    dt: float
    dx: float
    res: int  # nodes per axis = n_cells + 1
    gravity: tuple[float, ...]  # [D]
    wall_band: int  # nodes
    mass_threshold: float
    p_mass: float  # every particle's mass
    p_vol: float  # every particle's volume
    mu: float
    lam: float
    x: np.ndarray  # [N, D] initial positions
    U: np.ndarray  # [N, D, D] the step-0 add-mode control
    target_x: np.ndarray  # [N, D] the target point cloud (each point of mass p_mass)
    target: np.ndarray  # [res]*D target grid mass: mass-only P2G of target_x

    @property
    def n(self) -> int:
        return self.x.shape[0]

    @property
    def dim(self) -> int:
        return self.x.shape[1]


def build_scene(n_cells: int, steps: int, dt: float = DT) -> PeerScene:
    """The 2D peer scene (the disk) on an n_cells grid for ``steps`` steps."""
    grid, body = disk_particles(n_cells, dtype=torch.float64, E=E, nu=NU)
    target_x = disk_points(grid.dx) + torch.tensor(TARGET_SHIFT, dtype=torch.float64)
    return _scene(grid, body, target_x, CONTROL, GRAVITY, steps, dt)


def build_scene_3d(n_cells: int, steps: int, dt: float = DT) -> PeerScene:
    """The 3D peer scene (the ball) on an n_cells grid for ``steps`` steps."""
    grid = Grid.cube(n_cells)
    x = sample_points_3d(sphere(BALL_CENTER, BALL_RADIUS), grid.dx, BALL_PARTICLES_PER_CELL)
    body = Particles.uniform(x, 1.0, grid.dx ** 3 / BALL_PARTICLES_PER_CELL, E, NU)
    target_x = x + torch.tensor(TARGET_SHIFT_3D, dtype=torch.float64)
    return _scene(grid, body, target_x, CONTROL_3D, GRAVITY_3D, steps, dt)


def build_peer_scene(dim: int, n_cells: int, steps: int, dt: float = DT) -> PeerScene:
    """The 2D (disk) or 3D (ball) peer scene."""
    if dim not in (2, 3):
        raise ValueError(f"mpmtorch-bench-peers: dim must be 2 or 3, got {dim!r}")
    return (build_scene if dim == 2 else build_scene_3d)(n_cells, steps, dt)


def _scene(grid: Grid, body: Particles, target_x: torch.Tensor, control, gravity, steps: int, dt: float) -> PeerScene:
    """The PeerScene of ``body`` on ``grid``: the same control [D, D] for every particle, the target grid mass."""
    mu, lam = lame_parameters(torch.tensor(E, dtype=torch.float64), torch.tensor(NU, dtype=torch.float64))
    loss = GridMassLoss(target_x, body.mass, grid, body.mass, normalize=False)
    D = grid.dim
    U = torch.tensor(control, dtype=torch.float64).expand(body.n, D, D)
    return PeerScene(n_cells=grid.res[0] - 1, steps=steps, dt=dt, dx=grid.dx, res=grid.res[0], gravity=gravity,
                     wall_band=WALL_BAND, mass_threshold=MASS_THRESHOLD_RATIO * float(body.mass[0]),
                     p_mass=float(body.mass[0]), p_vol=float(body.vol[0]), mu=float(mu), lam=float(lam),
                     x=body.x.numpy().copy(), U=U.numpy().copy(), target_x=target_x.numpy().copy(),
                     target=loss.target.numpy().copy())


class MpmtorchRunner:
    """mpmtorch's side: Simulator (compiled backend by default) + ControlSchedule + GridMassLoss, public API only."""

    name = "mpmtorch"

    def __init__(self, scene: PeerScene, dtype: str = "float32", threads: int = 1, backend: str = "compiled"):
        self.scene, self.threads = scene, int(threads)
        self.dtype = {"float32": torch.float32, "float64": torch.float64}[dtype]
        torch.set_num_threads(self.threads)
        grid = Grid.square(scene.n_cells) if scene.dim == 2 else Grid.cube(scene.n_cells)
        x = torch.from_numpy(scene.x).to(self.dtype).contiguous()
        self.particles = Particles.uniform(x, 1.0, scene.p_vol, E, NU)
        self.sim = Simulator(grid, [FixedCorotated()], dt=scene.dt, gravity=scene.gravity,
                             walls=Walls.all("slip", scene.wall_band), backend=backend,
                             mass_threshold=scene.mass_threshold)
        self.U0 = torch.from_numpy(scene.U).to(self.dtype).contiguous()
        target_x = torch.from_numpy(scene.target_x).to(self.dtype).contiguous()
        self.loss = GridMassLoss(target_x, self.particles.mass, grid, self.particles.mass, normalize=False,
                                 backend=backend)

    def _rollout(self, U: torch.Tensor) -> torch.Tensor:
        final = self.sim.rollout(self.particles, self.scene.steps, ControlSchedule({0: U}, "add")).final
        return self.loss(final)

    def forward(self) -> float:
        with torch.no_grad():
            return float(self._rollout(self.U0))

    def forward_backward(self) -> tuple[float, np.ndarray]:
        U = self.U0.clone().requires_grad_(True)
        loss = self._rollout(U)
        (g,) = torch.autograd.grad(loss, [U])
        return float(loss.detach()), g.to(torch.float64).numpy()

    def close(self) -> None:
        pass
