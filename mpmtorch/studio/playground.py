"""The Playground tab's simulation (report §7.4), without any web framework: several bodies (elastic, snow, fluid)
in a box, advanced in real time with :class:`mpmtorch.Simulator` under ``torch.no_grad`` on a 64-cell grid, and a
gravity well that pulls them toward the pointer.

The well is an acceleration added to the particle velocities before each substep (the step's P2G carries it to the
grid), pointing at the well's centre ``p``:  a = s (p - x) / max(|p - x|, r0), so its magnitude is ``s`` beyond
``r0`` and falls linearly to 0 inside it (no singularity at the pointer). ``s`` is the strength slider (units/s^2).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Optional

import torch

from ..physics.grid import Grid, Walls
from ..physics.materials import FixedCorotated, Fluid, Snow
from ..physics.simulator import Simulator
from ..shapes import primitives as shp

# Material index of each kind in the simulator's material list.
MATERIALS = ("elastic", "snow", "fluid")
N_CELLS = 64
PPC = 4
# The three bodies: (kind, shape factory, E, nu). About 5,000 particles at 64 cells and 4 per cell.
BODIES = (
    ("elastic", lambda: shp.disk((0.24, 0.62), (0.34, 0.34))),
    ("snow", lambda: shp.rectangle((0.56, 0.70), (0.28, 0.28))),
    ("fluid", lambda: shp.rectangle((0.80, 0.30), (0.30, 0.46))),
)
DEFAULTS = {"E": 400.0, "nu": 0.2, "gravity": 20.0, "dt": 2.5e-4, "well": 150.0, "substeps": 8}
WELL_CORE = 0.05  # r0 (world units)
WALL_BAND = 3


@dataclass
class Params:
    E: float = DEFAULTS["E"]
    nu: float = DEFAULTS["nu"]
    gravity: float = DEFAULTS["gravity"]  # downward, units/s^2
    dt: float = DEFAULTS["dt"]
    well: float = DEFAULTS["well"]  # well strength, units/s^2
    substeps: int = DEFAULTS["substeps"]


class Playground:
    """One client's box of bodies. ``advance()`` runs ``substeps`` steps; ``well`` is None or the pointer (x, y)."""

    def __init__(self, params: Optional[Params] = None, dtype: torch.dtype = torch.float32):
        self.params = params or Params()
        self.dtype = dtype
        self.grid = Grid.square(N_CELLS)
        self.well: Optional[tuple[float, float]] = None
        self.steps = 0
        self.step_time_s = 0.0
        self.reset()

    # ---------------------------------------------------------------------------- scene

    def reset(self) -> None:
        parts, owner = None, []
        for b, (kind, make) in enumerate(BODIES):
            p = shp.sample_particles(make(), self.grid.dx, ppc=PPC, E=self.params.E, nu=self.params.nu,
                                     dtype=self.dtype)
            p.material[:] = MATERIALS.index(kind)
            owner.append(torch.full((p.n,), b, dtype=torch.int64))
            parts = p if parts is None else parts.cat(p)
        self.particles = parts
        self.owner = torch.cat(owner)  # [N] body index of each particle
        self.body_kind = [kind for kind, _ in BODIES]
        self.steps = 0
        self._rebuild()
        s = self.sim.initial_state(self.particles)
        self.state = type(s)(s.x.clone(), s.v.clone(), s.C.clone(), s.F.clone(),
                             torch.ones(self.particles.n, dtype=self.dtype))

    def _rebuild(self) -> None:
        """A simulator and body constants for the current parameters (cheap: no particle state is touched)."""
        p = self.params
        self.particles.E = torch.full_like(self.particles.mass, float(p.E))
        self.particles.nu = torch.full_like(self.particles.mass, float(p.nu))
        self.sim = Simulator(self.grid, [FixedCorotated(), Snow(), Fluid()], dt=float(p.dt),
                             gravity=(0.0, -float(p.gravity)), walls=Walls.all("slip", WALL_BAND),
                             out_of_domain="clamp", dt_policy="ignore", check_finite=False)
        self.body = self.sim.prepare(self.particles)

    @property
    def n(self) -> int:
        return self.particles.n

    def stable_dt(self) -> float:
        """Simulator.stable_dt of the bodies as they move now (CFL 0.5, their current velocities included)."""
        return float(self.sim.stable_dt(self.particles, self.state, cfl=0.5))

    def set_params(self, **changes) -> None:
        """Change E, nu, gravity, dt, well strength or substeps; out-of-range values raise ValueError."""
        checks = {"E": lambda v: 1.0 <= v <= 1e6, "nu": lambda v: -0.5 < v < 0.49, "gravity": lambda v: -200 <= v <= 200,
                  "dt": lambda v: 1e-6 <= v <= 5e-3, "well": lambda v: 0 <= v <= 1000, "substeps": lambda v: 1 <= v <= 100}
        for k, v in changes.items():
            if k not in checks:
                raise ValueError(f"Playground: unknown parameter {k!r}")
            v = float(v)
            if not math.isfinite(v) or not checks[k](v):
                raise ValueError(f"Playground: {k}={v} is out of range")
            setattr(self.params, k, int(v) if k == "substeps" else v)
        if set(changes) & {"E", "nu", "gravity", "dt"}:
            self._rebuild()

    def set_material(self, body: int, kind: str) -> None:
        """Switch body ``body`` (0, 1, 2) to ``kind`` (elastic, snow, fluid); its F and Jp restart at rest."""
        if kind not in MATERIALS or not 0 <= int(body) < len(BODIES):
            raise ValueError(f"Playground: body {body!r} / material {kind!r} unknown")
        idx = self.owner == int(body)
        self.particles.material[idx] = MATERIALS.index(kind)
        self.body_kind[int(body)] = kind
        self.state.F[idx] = torch.eye(2, dtype=self.dtype)
        self.state.Jp[idx] = 1.0
        self.body = self.sim.prepare(self.particles)

    # ---------------------------------------------------------------------------- time

    def advance(self, substeps: Optional[int] = None) -> None:
        """``substeps`` steps (default the parameter), the gravity well acting before each."""
        n = int(substeps or self.params.substeps)
        t0 = time.perf_counter()
        dt = self.sim.dt
        with torch.no_grad():
            s = self.state
            for _ in range(n):
                if self.well is not None and self.params.well > 0:
                    d = torch.tensor(self.well, dtype=self.dtype) - s.x  # [N, 2]
                    r = d.norm(dim=1, keepdim=True).clamp_min(WELL_CORE)
                    s.v.add_(d / r * (dt * self.params.well))
                s = self.sim.step(s, self.body)
                if s.Jp is None:
                    s.Jp = self.state.Jp
            self.state = s
        self.steps += n
        self.step_time_s = time.perf_counter() - t0

    def center_of_mass(self) -> tuple[float, float]:
        m = self.particles.mass
        c = (self.state.x * m[:, None]).sum(0) / m.sum()
        return float(c[0]), float(c[1])

    def energy_density(self) -> torch.Tensor:
        """Fixed-corotated elastic energy density per particle [N]: mu |F - R|^2 + lam/2 (J - 1)^2."""
        F = self.state.F
        a, b, c, d = F[:, 0, 0], F[:, 0, 1], F[:, 1, 0], F[:, 1, 1]
        # Closest rotation in 2D: the angle of (a + d, c - b).
        th = torch.atan2(c - b, a + d)
        co, si = torch.cos(th), torch.sin(th)
        dev = (a - co) ** 2 + (b + si) ** 2 + (c - si) ** 2 + (d - co) ** 2
        J = a * d - b * c
        return self.body.mu_full * dev + 0.5 * self.body.lam_full * (J - 1.0) ** 2

    def frame(self, energy: bool = False) -> dict:
        """What the browser draws: positions quantized to uint16 over [0, 1] and a colour index per particle
        (the material, or 0..15 levels of energy density)."""
        x = self.state.x.clamp(0.0, 1.0)
        q = (x * 65535.0).round().to(torch.int32).to(torch.uint16 if hasattr(torch, "uint16") else torch.int32)
        if energy:
            e = self.energy_density()
            level = (e / (e.max().clamp_min(1e-12))).sqrt().mul(15).round().to(torch.uint8) + 3
        else:
            level = self.particles.material.to(torch.uint8)
        return {"xy": q.numpy().astype("<u2").tobytes(), "color": level.numpy().tobytes()}
