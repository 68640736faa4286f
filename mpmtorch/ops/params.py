"""The non-tensor arguments of the ops, grouped as the schema groups them: grid, grid update, clamp.

One dataclass per group builds and checks its schema arguments once (``SubstepParams`` for the substep ops); the
public functions, the simulator, the fake kernels and the reference twins all take the same flat arguments from
``.args()``, in schema order (csrc/ops.cpp):

    grid:         float[] origin, float dx, int[] res, int order
    grid update:  float dt, float[] gravity, float drag, float mass_threshold, int[] wall_kind, int[] wall_band
    clamp:        bool clamp
    scenes:       int tiles   (B independent scenes laid back to back along axis 0; 1: one scene)

Why typed schema arguments and not a packed params tensor: the fake kernels need ``res`` as Python ints to give
the grid outputs their shapes (a tensor's values are data-dependent under torch.compile), opcheck and
torch.compile(fullgraph=True) guard typed ints/floats as constants, and each value keeps a name in the schema, so
the C++ checks can say which argument is wrong.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

from .stencil import SPLINE_ORDERS

__all__ = ["MAX_GRID_NODES", "GridSpec", "GridUpdate", "SubstepParams", "check_dt", "check_tiles"]

# The largest grid the ops accept (csrc/kernel_args.h, kMaxGridNodes): 1024^3 or 32768^2 nodes.
MAX_GRID_NODES = 2 ** 30


def _finite_numbers(op: str, name: str, seq, count: int) -> tuple[float, ...]:
    try:
        vals = tuple(float(g) for g in seq)
    except (TypeError, ValueError):
        raise TypeError(f"{op}: {name} must be a sequence of {count} numbers, got {seq!r}") from None
    if len(vals) != count:
        raise ValueError(f"{op}: {name} must have {count} entries, got {len(vals)}")
    return vals


def check_dt(op: str, dt) -> float:
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not (dt >= 0) or dt == math.inf:
        raise ValueError(f"{op}: dt must be a finite number >= 0, got {dt!r}")
    return float(dt)


@dataclass(frozen=True)
class GridSpec:
    """origin [D] and dx (world units), res [D] (nodes per axis), order (2 quadratic, 3 cubic B-spline)."""

    origin: tuple[float, ...]
    dx: float
    res: tuple[int, ...]
    order: int = 2

    @classmethod
    def checked(cls, op: str, origin, dx, res, order, D: int) -> "GridSpec":
        """The spec of these arguments, or the error (naming op and argument) the C++ checks would raise."""
        if isinstance(order, bool) or not isinstance(order, int) or order not in SPLINE_ORDERS:
            raise ValueError(f"{op}: order must be 2 (quadratic) or 3 (cubic B-spline), got {order!r}")
        try:
            origin = tuple(float(o) for o in origin)
        except (TypeError, ValueError):
            raise TypeError(f"{op}: origin must be a sequence of {D} numbers, got {origin!r}") from None
        if len(origin) != D:
            raise ValueError(f"{op}: origin must have {D} entries, got {len(origin)}")
        if not all(math.isfinite(o) for o in origin):
            raise ValueError(f"{op}: origin must be finite, got {list(origin)}")
        if isinstance(dx, bool) or not isinstance(dx, (int, float)) or not (0 < dx < math.inf):
            raise ValueError(f"{op}: dx must be a positive finite number, got {dx!r}")
        res = tuple(int(r) for r in res)
        if len(res) != D:
            raise ValueError(f"{op}: res must have {D} entries, got {len(res)}")
        if any(r < order + 1 for r in res):
            raise ValueError(f"{op}: every res entry must be at least {order + 1} (the stencil width), got {list(res)}")
        if math.prod(res) > MAX_GRID_NODES:
            raise ValueError(f"{op}: res {list(res)} has more than 2**30 nodes, the largest grid the ops accept")
        return cls(origin, float(dx), res, int(order))

    def args(self) -> tuple:
        return list(self.origin), self.dx, list(self.res), self.order


@dataclass(frozen=True)
class GridUpdate:
    """dt (s), gravity [D] (units/s^2), drag (1/s, v *= 1 - dt drag), mass_threshold (nodes at or below it are
    empty), wall_kind / wall_band [2 D] (low, high per axis; kinds 0 none, 1 slip, 2 sticky; bands in nodes)."""

    dt: float
    gravity: tuple[float, ...]
    drag: float
    mass_threshold: float
    wall_kind: tuple[int, ...]
    wall_band: tuple[int, ...]

    @classmethod
    def checked(cls, op: str, dt, gravity, drag, mass_threshold, wall_kind, wall_band, D: int) -> "GridUpdate":
        dt = check_dt(op, dt)
        gravity = _finite_numbers(op, "gravity", gravity, D)
        if not all(math.isfinite(g) for g in gravity):
            raise ValueError(f"{op}: gravity must be finite, got {list(gravity)}")
        if isinstance(drag, bool) or not isinstance(drag, (int, float)) or not (0 <= dt * drag < 1):
            raise ValueError(f"{op}: drag must satisfy 0 <= dt * drag < 1, got drag {drag!r} with dt {dt!r}")
        if not isinstance(mass_threshold, (int, float)) or not (mass_threshold >= 0):
            raise ValueError(f"{op}: mass_threshold must be a number >= 0, got {mass_threshold!r}")
        kinds = _finite_numbers(op, "wall_kind", wall_kind, 2 * D)
        if any(k not in (0.0, 1.0, 2.0) for k in kinds):
            raise ValueError(f"{op}: wall_kind entries must be 0 (none), 1 (slip) or 2 (sticky), got {list(wall_kind)}")
        bands = _finite_numbers(op, "wall_band", wall_band, 2 * D)
        if any(b < 0 or b != int(b) for b in bands):
            raise ValueError(f"{op}: wall_band entries must be >= 0 (whole nodes), got {list(wall_band)}")
        return cls(dt, gravity, float(drag), float(mass_threshold), tuple(int(k) for k in kinds),
                   tuple(int(b) for b in bands))

    def args(self) -> tuple:
        return self.dt, list(self.gravity), self.drag, self.mass_threshold, list(self.wall_kind), list(self.wall_band)


def check_tiles(op: str, tiles, res: Sequence[int], order: int) -> int:
    """The number of scenes tiled along axis 0, checked against the grid: it must divide res[0] into tiles at least
    one stencil wide."""
    if isinstance(tiles, bool) or not isinstance(tiles, int) or tiles < 1:
        raise ValueError(f"{op}: tiles must be an int >= 1 (the number of scenes along axis 0), got {tiles!r}")
    if res[0] % tiles or res[0] // tiles < order + 1:
        raise ValueError(f"{op}: tiles {tiles} must divide res[0] = {res[0]} into scenes of at least {order + 1} "
                         f"nodes (the stencil width)")
    return tiles


@dataclass(frozen=True)
class SubstepParams:
    """Everything but the particle tensors of one substep: the grid, the grid update, whether positions are
    clamped into the grid (True) or an out-of-grid particle is an error (False), and ``tiles``: how many independent
    scenes the grid holds back to back along axis 0 (each scene's walls and clamp act at its own faces; see
    mpmtorch.BatchedScenes). Build with :meth:`build` (checks every field); ``args()`` is the flat schema tail of
    ``torch.ops.mpmtorch.substep``, computed once."""

    grid: GridSpec
    update: GridUpdate
    clamp: bool
    tiles: int = 1

    @classmethod
    def build(cls, origin: Sequence[float], dx: float, res: Sequence[int], order: int, dt: float,
              gravity: Sequence[float], drag: float, mass_threshold: float, wall_kind: Sequence[int],
              wall_band: Sequence[int], clamp: bool, tiles: int = 1, op: str = "mpmtorch.substep") -> "SubstepParams":
        D = len(res) if isinstance(res, (list, tuple)) else 2
        grid = GridSpec.checked(op, origin, dx, res, order, D)
        update = GridUpdate.checked(op, dt, gravity, drag, mass_threshold, wall_kind, wall_band, D)
        return cls(grid, update, bool(clamp), check_tiles(op, tiles, grid.res, grid.order))

    @property
    def dim(self) -> int:
        return len(self.grid.res)

    def args(self) -> tuple:
        cached = self.__dict__.get("_args")
        if cached is None:
            cached = (*self.grid.args(), *self.update.args(), self.clamp, self.tiles)
            object.__setattr__(self, "_args", cached)
        return cached
