"""The Playground tab's simulation (report §7.4), without any web framework: several bodies (elastic, snow, fluid)
in a box, advanced in real time with :class:`mpmtorch.Simulator` under ``torch.no_grad`` on a 64-cell grid, and a
gravity well that pulls them toward the pointer.

The well is an acceleration added to the particle velocities before each substep (the step's P2G carries it to the
grid), pointing at the well's centre ``p``:  a = s (p - x) / max(|p - x|, r0), so its magnitude is ``s`` beyond
``r0`` and falls linearly to 0 inside it (no singularity at the pointer). ``s`` is the strength slider (units/s^2).

New bodies join the running simulation (:meth:`Playground.add_body`): a brush stroke (:func:`stroke_shape`, the
points within ``radius`` of the pointer's path) or a built-in shape dropped at a point (:func:`drop_shape`), filled
at the scene's particle spacing, at rest, of one material. Their particles are kept only inside the box's interior
(off the wall band) and off cells that already hold particles (a body painted over another would start compressed
and burst); a body that leaves none, or that would take the scene past ``PARTICLE_BUDGET``, is refused with a
:class:`BodyRefused` naming why. ``reset()`` restores the default scene.

All scene edits and ``advance()`` hold one lock: the page's event handlers run beside the frame loop's thread.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Optional

import torch

from ..physics.grid import Grid, Walls
from ..physics.materials import FixedCorotated, Fluid, Snow
from ..physics.particles import Particles, State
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
# The most particles the scene may hold once bodies are drawn or dropped: twice the default scene (the frame-rate
# goal is stated for the default ~5,000; a full budget cost 1.6x its CPU time per frame, README).
PARTICLE_BUDGET = 10_000
# Built-in shapes a click drops, their width (world units), and the brush radius range of a drawn stroke.
DROP_SHAPES = {"disk": shp.disk, "square": shp.square, "star": shp.star, "heart": shp.heart}
DROP_SIZE = 0.16
BRUSH_RADIUS = (0.01, 0.1)
DEFAULT_BRUSH = 0.035
# A stroke keeps a point only once the pointer has moved this fraction of the radius, and at most this many points
# (the inside test costs lattice points x segments).
STROKE_SPACING = 0.5
MAX_STROKE_POINTS = 200


class BodyRefused(ValueError):
    """A drawn or dropped body the playground does not add; the message says why and what to do."""


def _point(p, what: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in p)
    except (TypeError, ValueError):
        raise BodyRefused(f"{what}: {p!r} is not a point (x, y)") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise BodyRefused(f"{what}: ({x}, {y}) is not finite")
    return x, y


def stroke_shape(points, radius: float) -> shp.Shape:
    """The region within ``radius`` of the polyline through ``points`` [(x, y), ...] (one point: a disk)."""
    if not (isinstance(radius, (int, float)) and BRUSH_RADIUS[0] <= radius <= BRUSH_RADIUS[1]):
        raise BodyRefused(f"brush radius must be in [{BRUSH_RADIUS[0]}, {BRUSH_RADIUS[1]}], got {radius!r}")
    pts = [_point(p, "stroke point") for p in points]
    if not pts:
        raise BodyRefused("a stroke needs at least one point")
    kept = [pts[0]]
    for p in pts[1:]:
        if math.dist(p, kept[-1]) >= STROKE_SPACING * radius:
            kept.append(p)
    if len(kept) > MAX_STROKE_POINTS:  # evenly thinned, the last point kept
        step = len(kept) / MAX_STROKE_POINTS
        kept = [kept[int(i * step)] for i in range(MAX_STROKE_POINTS - 1)] + [kept[-1]]
    P = torch.tensor(kept, dtype=torch.float64)  # [K, 2]
    lo, hi = P.min(0).values - radius, P.max(0).values + radius
    center, size = (lo + hi) / 2, hi - lo
    A, B = (P[:-1], P[1:]) if len(kept) > 1 else (P, P)
    d = B - A
    dd = (d * d).sum(1).clamp_min(1e-30)

    def unit_contains(u: torch.Tensor) -> torch.Tensor:
        p = center + u * (size / 2)  # world points [M, 2]
        t = (((p[:, None, :] - A[None]) * d[None]).sum(2) / dd).clamp(0.0, 1.0)  # [M, S]
        gap = p[:, None, :] - (A[None] + t[..., None] * d[None])
        return (gap * gap).sum(2).min(1).values <= radius * radius

    return shp.Shape(unit_contains, center.tolist(), size.tolist(), name=f"stroke of {len(kept)} points")


def drop_shape(name: str, at) -> shp.Shape:
    """The built-in shape ``name`` (one of DROP_SHAPES), DROP_SIZE wide, centred at ``at``."""
    if name not in DROP_SHAPES:
        raise BodyRefused(f"shape must be one of {list(DROP_SHAPES)}, got {name!r}")
    return DROP_SHAPES[name](_point(at, "drop point"), DROP_SIZE)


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
        self.lock = threading.RLock()
        self.reset()

    # ---------------------------------------------------------------------------- scene

    def reset(self) -> None:
        """The default scene: the three bodies of BODIES at rest, drawn and dropped bodies gone."""
        with self.lock:
            self._reset()

    def _reset(self) -> None:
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
            with self.lock:
                self._rebuild()

    def set_material(self, body: int, kind: str) -> None:
        """Switch body ``body`` (0, 1, 2, then drawn bodies) to ``kind`` (elastic, snow, fluid); its F and Jp restart
        at rest."""
        with self.lock:
            if kind not in MATERIALS or not 0 <= int(body) < len(self.body_kind):
                raise ValueError(f"Playground: body {body!r} / material {kind!r} unknown")
            idx = self.owner == int(body)
            self.particles.material[idx] = MATERIALS.index(kind)
            self.body_kind[int(body)] = kind
            self.state.F[idx] = torch.eye(2, dtype=self.dtype)
            self.state.Jp[idx] = 1.0
            self.body = self.sim.prepare(self.particles)

    def interior(self) -> tuple[float, float]:
        """The box's interior (lo, hi) on both axes: the grid without its wall band."""
        g = self.grid
        return float(g.origin[0] + WALL_BAND * g.dx), float(g.origin[0] + (g.res[0] - 1 - WALL_BAND) * g.dx)

    def drop_body(self, kind: str, name: str, at) -> int:
        """Drop the built-in shape ``name`` of material ``kind`` centred at ``at``, which must lie in the box's
        interior; returns how many particles it added (see add_body)."""
        x, y = _point(at, "drop point")
        lo, hi = self.interior()
        if not (lo <= x <= hi and lo <= y <= hi):
            raise BodyRefused(f"the drop point ({x:.3f}, {y:.3f}) is outside the box (the interior is [{lo:.3f}, "
                              f"{hi:.3f}] on both axes, inside the walls); click inside it")
        return self.add_body(kind, drop_shape(name, (x, y)))

    def add_body(self, kind: str, shape: shp.Shape) -> int:
        """Fill ``shape`` with particles of material ``kind`` at rest and add them as a new body; returns how many.

        Raises BodyRefused (a ValueError) when the material is unknown, the shape leaves no particle inside the box's
        interior and off the cells the bodies occupy, or the scene would pass PARTICLE_BUDGET."""
        if kind not in MATERIALS:
            raise BodyRefused(f"material must be one of {list(MATERIALS)}, got {kind!r}")
        lo, hi = self.interior()
        x = shp.sample_points(shape, self.grid.dx, ppc=PPC, dtype=self.dtype)
        inside = ((x >= lo) & (x <= hi)).all(1)
        if not bool(inside.any()):
            raise BodyRefused(f"the new {kind} {shape.name} lies outside the box (the interior is [{lo:.3f}, "
                              f"{hi:.3f}] on both axes); draw or drop it inside")
        x = x[inside]
        with self.lock:
            def cell(p):  # one integer per grid cell
                ij = (p / self.grid.dx).floor().to(torch.int64)
                return ij[:, 0] * (1 << 20) + ij[:, 1]

            free = ~torch.isin(cell(x), cell(self.state.x.detach()))
            if not bool(free.any()):
                raise BodyRefused(f"the new {kind} {shape.name} lies entirely over the bodies already there; draw or "
                                  f"drop it in free space")
            x = x[free]
            if self.n + x.shape[0] > PARTICLE_BUDGET:
                raise BodyRefused(f"the new {kind} body needs {x.shape[0]:,} particles and the scene holds "
                                  f"{self.n:,}: over the budget of {PARTICLE_BUDGET:,}; draw a smaller one, or reset")
            new = Particles.uniform(x, density=1.0, vol_per_particle=self.grid.dx ** 2 / PPC, E=self.params.E,
                                    nu=self.params.nu, material=MATERIALS.index(kind))
            b = len(self.body_kind)
            self.particles = self.particles.cat(new)
            self.owner = torch.cat([self.owner, torch.full((new.n,), b, dtype=torch.int64)])
            self.body_kind.append(kind)
            s, z = self.state, new.initial_state(plastic=True)
            self.state = State(torch.cat([s.x, z.x]), torch.cat([s.v, z.v]), torch.cat([s.C, z.C]),
                               torch.cat([s.F, z.F]), torch.cat([s.Jp, z.Jp]))
            self.body = self.sim.prepare(self.particles)
            return new.n

    # ---------------------------------------------------------------------------- time

    def advance(self, substeps: Optional[int] = None) -> None:
        """``substeps`` steps (default the parameter), the gravity well acting before each."""
        n = int(substeps or self.params.substeps)
        with self.lock:
            self._advance(n)

    def _advance(self, n: int) -> None:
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
        with self.lock:
            return self._center_of_mass()

    def _center_of_mass(self) -> tuple[float, float]:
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
        with self.lock:
            return self._frame(energy)

    def _frame(self, energy: bool) -> dict:
        x = self.state.x.clamp(0.0, 1.0)
        q = (x * 65535.0).round().to(torch.int32).to(torch.uint16 if hasattr(torch, "uint16") else torch.int32)
        if energy:
            e = self.energy_density()
            level = (e / (e.max().clamp_min(1e-12))).sqrt().mul(15).round().to(torch.uint8) + 3
        else:
            level = self.particles.material.to(torch.uint8)
        return {"xy": q.numpy().astype("<u2").tobytes(), "color": level.numpy().tobytes()}
