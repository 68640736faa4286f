"""Built-in 3D shapes (solids) as inside tests, their unions / differences / intersections, and the 3D lattice sampler.

A :class:`Solid` is a region of space given by ``contains(points [M, 3]) -> bool [M]`` and an axis-aligned bounding
box ``(xmin, ymin, zmin, xmax, ymax, zmax)``, in world units; ``volume`` is its closed-form volume where known
(None otherwise: count sampled points). Built-ins are placed by a centre and their sizes in world units:
:func:`sphere`, :func:`box`, :func:`torus`, :func:`capsule`, :func:`cylinder`. CSG combines inside tests:
``a | b`` (union), ``a - b`` (difference), ``a & b`` (intersection), or :func:`union`, :func:`difference`,
:func:`intersection`; the bounding box follows (the first operand's for a difference), the volume is lost.

Sampling (:func:`sample_points_3d`, :func:`sample_particles_3d`): a cubic lattice of spacing ``h = dx / ppc^(1/3)``,
i.e. ``ppc`` points per grid cell of volume ``dx^3``, with points at ``lattice_origin + (i + 1/2) h``; each point
may be jittered by a uniform offset of up to ``jitter * h / 2`` per axis (deterministic under ``seed``); the points
inside the solid are kept. Every particle then stands for the volume ``vol = dx^3 / ppc`` and carries
``mass = density * vol``.
"""

from __future__ import annotations

import math
from typing import Callable, Optional, Sequence, Union

import numpy as np
import torch

from ..physics.particles import Particles
from .lattice import check_positive as _check_positive, lattice_points
from .primitives import DEFAULT_E, DEFAULT_NU

__all__ = [
    "Solid",
    "sphere",
    "box",
    "torus",
    "capsule",
    "cylinder",
    "union",
    "difference",
    "intersection",
    "sample_points_3d",
    "sample_particles_3d",
]

Vec3 = Union[float, Sequence[float]]
BBox3 = tuple[float, float, float, float, float, float]
AXIS_INDEX = {"x": 0, "y": 1, "z": 2}


def _triple(name: str, value, positive: bool = False) -> tuple[float, float, float]:
    try:
        if isinstance(value, (int, float)):
            t = (float(value),) * 3
        else:
            t = tuple(float(v) for v in value)
            if len(t) != 3:
                raise ValueError
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or three numbers (x, y, z), got {value!r}") from None
    if not all(math.isfinite(v) for v in t):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and not all(v > 0 for v in t):
        raise ValueError(f"{name} must be positive, got {value!r}")
    return t


def _positive(op: str, name: str, value) -> float:
    if not isinstance(value, (int, float)) or not math.isfinite(value) or not value > 0:
        raise ValueError(f"{op}: {name} must be a positive finite number, got {value!r}")
    return float(value)


def as_points_3d(points, op: str) -> torch.Tensor:
    """Points [M, 3] as a float64 tensor (on their device), with a clear error for anything else."""
    if not isinstance(points, torch.Tensor):
        points = torch.as_tensor(np.asarray(points, dtype=np.float64))
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"{op}: points must have shape [M, 3], got {list(points.shape)}")
    if not (points.dtype.is_floating_point or points.dtype in (torch.int32, torch.int64)):
        raise TypeError(f"{op}: points must be a real-valued tensor, got {points.dtype}")
    return points.detach().to(torch.float64)


class Solid:
    """A 3D region: an inside test in world coordinates with a bounding box.

    Args:
        contains: function of world points p [M, 3] (float64) returning bool [M].
        bbox: (xmin, ymin, zmin, xmax, ymax, zmax), bounds of the region (world units).
        volume: the region's volume (world units^3), or None if not known in closed form.
        name: a short description, used in messages and ``repr``.
    """

    def __init__(self, contains: Callable[[torch.Tensor], torch.Tensor], bbox: Sequence[float],
                 volume: Optional[float] = None, name: str = "solid"):
        b = tuple(float(v) for v in bbox)
        if len(b) != 6 or not all(b[a + 3] >= b[a] for a in range(3)):
            raise ValueError(f"{name}: bbox must be (xmin, ymin, zmin, xmax, ymax, zmax), got {bbox!r}")
        self._contains = contains
        self.bbox: BBox3 = b  # type: ignore[assignment]
        self.volume = None if volume is None else float(volume)
        self.name = name

    def contains(self, points) -> torch.Tensor:
        """Inside test: points [M, 3] (world units, tensor or array) -> bool [M] tensor on the points' device."""
        return self._contains(as_points_3d(points, f"{self.name}.contains"))

    def translated(self, offset: Vec3) -> "Solid":
        """The same solid moved by ``offset`` (x, y, z)."""
        o = torch.tensor(_triple("offset", offset), dtype=torch.float64)
        b = self.bbox
        return Solid(lambda p: self._contains(p - o.to(p.device)),
                     tuple(b[a] + float(o[a % 3]) for a in range(6)), self.volume, f"{self.name}+offset")

    def __or__(self, other: "Solid") -> "Solid":
        return union(self, other)

    def __sub__(self, other: "Solid") -> "Solid":
        return difference(self, other)

    def __and__(self, other: "Solid") -> "Solid":
        return intersection(self, other)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name}, bbox={tuple(round(v, 6) for v in self.bbox)})"


def _check_solids(op: str, solids) -> list[Solid]:
    if len(solids) == 0:
        raise ValueError(f"{op}: needs at least one solid")
    for s in solids:
        if not isinstance(s, Solid):
            raise TypeError(f"{op}: operands must be mpmtorch.shapes.Solid, got {type(s).__name__}")
    return list(solids)


def union(*solids: Solid) -> Solid:
    """Points inside any of ``solids``."""
    ss = _check_solids("union", solids)

    def inside(p):
        out = ss[0]._contains(p)
        for s in ss[1:]:
            out = out | s._contains(p)
        return out

    lo = [min(s.bbox[a] for s in ss) for a in range(3)]
    hi = [max(s.bbox[a + 3] for s in ss) for a in range(3)]
    return Solid(inside, (*lo, *hi), None, "union(" + ", ".join(s.name for s in ss) + ")")


def intersection(*solids: Solid) -> Solid:
    """Points inside all of ``solids``."""
    ss = _check_solids("intersection", solids)

    def inside(p):
        out = ss[0]._contains(p)
        for s in ss[1:]:
            out = out & s._contains(p)
        return out

    lo = [max(s.bbox[a] for s in ss) for a in range(3)]
    hi = [min(s.bbox[a + 3] for s in ss) for a in range(3)]
    hi = [max(h, l) for h, l in zip(hi, lo)]  # disjoint boxes: an empty (zero-size) box
    return Solid(inside, (*lo, *hi), None, "intersection(" + ", ".join(s.name for s in ss) + ")")


def difference(a: Solid, *cut: Solid) -> Solid:
    """Points inside ``a`` and inside none of ``cut``."""
    ss = _check_solids("difference", (a, *cut))

    def inside(p):
        out = ss[0]._contains(p)
        for s in ss[1:]:
            out = out & ~s._contains(p)
        return out

    return Solid(inside, a.bbox, None, f"difference({a.name} - " + ", ".join(s.name for s in ss[1:]) + ")")


# --------------------------------------------------------------------------------------------------- built-ins


def sphere(center: Vec3 = (0.5, 0.5, 0.5), radius: float = 0.25) -> Solid:
    """A ball of ``radius`` about ``center``. Volume 4/3 pi r^3."""
    c = torch.tensor(_triple("sphere: center", center), dtype=torch.float64)
    r = _positive("sphere", "radius", radius)

    def inside(p):
        return ((p - c.to(p.device)) ** 2).sum(1) <= r * r

    cx, cy, cz = c.tolist()
    return Solid(inside, (cx - r, cy - r, cz - r, cx + r, cy + r, cz + r), 4.0 / 3.0 * math.pi * r ** 3,
                 f"sphere(r={r:g})")


def box(center: Vec3 = (0.5, 0.5, 0.5), size: Vec3 = 0.5) -> Solid:
    """An axis-aligned box of edge lengths ``size`` (a number: a cube) about ``center``. Volume = product of sizes."""
    c = _triple("box: center", center)
    s = _triple("box: size", size, positive=True)
    lo = torch.tensor([c[a] - s[a] / 2 for a in range(3)], dtype=torch.float64)
    hi = torch.tensor([c[a] + s[a] / 2 for a in range(3)], dtype=torch.float64)

    def inside(p):
        return ((p >= lo.to(p.device)) & (p <= hi.to(p.device))).all(1)

    return Solid(inside, (*lo.tolist(), *hi.tolist()), s[0] * s[1] * s[2], f"box({s[0]:g}x{s[1]:g}x{s[2]:g})")


def _axis(op: str, axis: str) -> int:
    if axis not in AXIS_INDEX:
        raise ValueError(f"{op}: axis must be 'x', 'y' or 'z', got {axis!r}")
    return AXIS_INDEX[axis]


def torus(center: Vec3 = (0.5, 0.5, 0.5), major_radius: float = 0.2, minor_radius: float = 0.08,
          axis: str = "z") -> Solid:
    """A solid torus: points within ``minor_radius`` of the circle of ``major_radius`` about ``center`` in the plane
    normal to ``axis``. Needs minor < major (a ring with a hole). Volume 2 pi^2 R r^2."""
    op = "torus"
    R = _positive(op, "major_radius", major_radius)
    r = _positive(op, "minor_radius", minor_radius)
    if not r < R:
        raise ValueError(f"{op}: minor_radius ({r}) must be smaller than major_radius ({R}), or the torus has no hole")
    k = _axis(op, axis)
    c = torch.tensor(_triple("torus: center", center), dtype=torch.float64)
    plane = [a for a in range(3) if a != k]

    def inside(p):
        d = p - c.to(p.device)
        rho = torch.sqrt(d[:, plane[0]] ** 2 + d[:, plane[1]] ** 2)
        return (rho - R) ** 2 + d[:, k] ** 2 <= r * r

    ext = [R + r] * 3
    ext[k] = r
    cc = c.tolist()
    return Solid(inside, (*(cc[a] - ext[a] for a in range(3)), *(cc[a] + ext[a] for a in range(3))),
                 2.0 * math.pi ** 2 * R * r * r, f"torus(R={R:g}, r={r:g}, axis={axis})")


def capsule(a: Vec3 = (0.35, 0.5, 0.5), b: Vec3 = (0.65, 0.5, 0.5), radius: float = 0.1) -> Solid:
    """Points within ``radius`` of the segment from ``a`` to ``b``. Volume pi r^2 |b - a| + 4/3 pi r^3."""
    op = "capsule"
    r = _positive(op, "radius", radius)
    A = torch.tensor(_triple("capsule: a", a), dtype=torch.float64)
    B = torch.tensor(_triple("capsule: b", b), dtype=torch.float64)
    ab = B - A
    L2 = float((ab * ab).sum())

    def inside(p):
        d = p - A.to(p.device)
        t = (d @ ab.to(p.device)) / L2 if L2 > 0 else torch.zeros_like(d[:, 0])
        q = d - t.clamp(0.0, 1.0)[:, None] * ab.to(p.device)
        return (q * q).sum(1) <= r * r

    lo = torch.minimum(A, B) - r
    hi = torch.maximum(A, B) + r
    return Solid(inside, (*lo.tolist(), *hi.tolist()), math.pi * r * r * math.sqrt(L2) + 4.0 / 3.0 * math.pi * r ** 3,
                 f"capsule(r={r:g}, length={math.sqrt(L2):g})")


def cylinder(center: Vec3 = (0.5, 0.5, 0.5), radius: float = 0.2, height: float = 0.4, axis: str = "z") -> Solid:
    """A solid circular cylinder along ``axis``. Volume pi r^2 h."""
    op = "cylinder"
    r = _positive(op, "radius", radius)
    h = _positive(op, "height", height)
    k = _axis(op, axis)
    c = torch.tensor(_triple("cylinder: center", center), dtype=torch.float64)
    plane = [a for a in range(3) if a != k]

    def inside(p):
        d = p - c.to(p.device)
        return (d[:, plane[0]] ** 2 + d[:, plane[1]] ** 2 <= r * r) & (d[:, k].abs() <= h / 2)

    ext = [r] * 3
    ext[k] = h / 2
    cc = c.tolist()
    return Solid(inside, (*(cc[a] - ext[a] for a in range(3)), *(cc[a] + ext[a] for a in range(3))),
                 math.pi * r * r * h, f"cylinder(r={r:g}, h={h:g}, axis={axis})")


# --------------------------------------------------------------------------------------------------- sampling


def sample_points_3d(solid: Solid, dx: float, ppc: float = 8, jitter: float = 0.0, seed: int = 0,
                     dtype: torch.dtype = torch.float64, device=None,
                     lattice_origin: Sequence[float] = (0.0, 0.0, 0.0)) -> torch.Tensor:
    """Lattice points inside ``solid``: positions [M, 3] (world units), ``ppc`` per cell of volume dx^3.

    Lattice spacing ``h = dx / ppc^(1/3)``; points at ``lattice_origin + (i + 1/2) h``, moved by a uniform offset in
    ``[-jitter h / 2, jitter h / 2]`` per axis (``0 <= jitter <= 1``, from a ``torch.Generator`` seeded with
    ``seed``: the same arguments give the same points). Points are ordered by z, then y, then x. The sampler is
    :func:`mpmtorch.shapes.lattice.lattice_points`, shared with the 2D one.
    """
    op = "sample_points_3d"
    if not isinstance(solid, Solid):
        raise TypeError(f"{op}: solid must be a mpmtorch.shapes.Solid, got {type(solid).__name__}")
    return lattice_points(op, solid.name, solid.contains, solid.bbox, dx, ppc, jitter, seed, dtype, device,
                          _triple("lattice_origin", lattice_origin))


def sample_particles_3d(solid: Solid, dx: float, ppc: float = 8, jitter: float = 0.0, seed: int = 0,
                        density: float = 1.0, E: float = DEFAULT_E, nu: float = DEFAULT_NU, material: int = 0,
                        dtype: torch.dtype = torch.float64, device=None,
                        lattice_origin: Sequence[float] = (0.0, 0.0, 0.0)) -> Particles:
    """Particles [N, 3] filling ``solid``: positions from :func:`sample_points_3d`, vol = dx^3 / ppc,
    mass = density * vol (density in mass per unit volume). Other arguments as
    :func:`mpmtorch.shapes.sample_particles`. Raises ValueError if no lattice point falls inside the solid."""
    op = "sample_particles_3d"
    density = _check_positive(op, "density", density)
    E = _check_positive(op, "E", E)
    if not isinstance(nu, (int, float)) or not -1.0 < nu < 0.5:
        raise ValueError(f"{op}: nu (Poisson ratio) must be in (-1, 0.5), got {nu!r}")
    if int(material) != material or material < 0:
        raise ValueError(f"{op}: material must be a non-negative integer index, got {material!r}")
    x = sample_points_3d(solid, dx, ppc, jitter, seed, dtype, device, lattice_origin)
    if x.shape[0] == 0:
        raise ValueError(f"{op}: no lattice point of spacing dx/ppc^(1/3) = {dx / ppc ** (1 / 3):.4g} falls inside "
                         f"{solid.name} (bbox {tuple(round(v, 6) for v in solid.bbox)}); use a smaller dx, a larger "
                         f"ppc or a larger solid")
    return Particles.uniform(x, density=density, vol_per_particle=dx ** 3 / ppc, E=E, nu=nu, material=int(material))
