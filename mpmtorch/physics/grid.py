"""Grid geometry and walls of a scene.

A grid is ``origin`` (world units), ``dx`` (node spacing) and ``res`` (nodes per axis); node i sits at
origin + i dx, in 2D (res and origin of length 2) or 3D (length 3). Walls act on grid velocities, one per side of
each axis, with a band thickness in nodes: four in 2D, six in 3D.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

WALL_KINDS = {"none": 0, "slip": 1, "sticky": 2}


@dataclass(frozen=True)
class Grid:
    """A regular 2D or 3D grid. ``Grid.square(n)`` spans [0, size]^2 and ``Grid.cube(n)`` [0, size]^3 with n cells
    (n + 1 nodes) per axis."""

    res: tuple[int, ...]
    dx: float
    origin: Optional[tuple[float, ...]] = None  # default: zeros, one per axis

    def __post_init__(self):
        if self.origin is None:
            object.__setattr__(self, "origin", (0.0,) * len(self.res))
        if len(self.res) not in (2, 3) or len(self.origin) != len(self.res):
            raise ValueError(f"Grid: res and origin must both have 2 entries (2D) or 3 entries (3D), got res "
                             f"{tuple(self.res)} and origin {tuple(self.origin)}")
        if any(int(r) < 4 for r in self.res):
            raise ValueError(f"Grid: res must be at least 4 nodes per axis, got {self.res}")
        if not (self.dx > 0):
            raise ValueError(f"Grid: dx must be positive, got {self.dx}")
        object.__setattr__(self, "res", tuple(int(r) for r in self.res))
        object.__setattr__(self, "origin", tuple(float(o) for o in self.origin))
        object.__setattr__(self, "dx", float(self.dx))

    @staticmethod
    def square(n_cells: int, size: float = 1.0, origin: Sequence[float] = (0.0, 0.0)) -> "Grid":
        """n_cells cells per axis over [origin, origin + size]: res = n_cells + 1 nodes, dx = size / n_cells."""
        if n_cells < 3:
            raise ValueError(f"Grid.square: n_cells must be at least 3, got {n_cells}")
        return Grid(res=(n_cells + 1, n_cells + 1), dx=size / n_cells, origin=tuple(origin))

    @staticmethod
    def cube(n_cells: int, size: float = 1.0, origin: Sequence[float] = (0.0, 0.0, 0.0)) -> "Grid":
        """3D: n_cells cells per axis over [origin, origin + size]^3: res = n_cells + 1 nodes, dx = size / n_cells."""
        if n_cells < 3:
            raise ValueError(f"Grid.cube: n_cells must be at least 3, got {n_cells}")
        return Grid(res=(n_cells + 1,) * 3, dx=size / n_cells, origin=tuple(origin))

    @property
    def dim(self) -> int:
        return len(self.res)

    @property
    def upper(self) -> tuple[float, ...]:
        """World position of the last node on each axis."""
        return tuple(o + (r - 1) * self.dx for o, r in zip(self.origin, self.res))

    @property
    def num_nodes(self) -> int:
        n = 1
        for r in self.res:
            n *= r
        return n

    def refined(self, factor: int) -> "Grid":
        """The same domain with ``factor`` times finer spacing (for a finer target grid, report §6.2)."""
        if factor < 1:
            raise ValueError(f"Grid.refined: factor must be >= 1, got {factor}")
        return Grid(res=tuple((r - 1) * factor + 1 for r in self.res), dx=self.dx / factor, origin=self.origin)


@dataclass(frozen=True)
class Wall:
    """One wall: ``kind`` none | slip (the component into the wall is removed) | sticky (v = 0); ``band`` nodes."""

    kind: str = "slip"
    band: int = 3

    def __post_init__(self):
        if self.kind not in WALL_KINDS:
            raise ValueError(f"Wall: kind must be one of {sorted(WALL_KINDS)}, got {self.kind!r}")
        if int(self.band) < 0:
            raise ValueError(f"Wall: band must be >= 0 nodes, got {self.band}")


@dataclass(frozen=True)
class Walls:
    """The walls of a box: left/right (x low/high), bottom/top (y low/high) and, in 3D, back/front (z low/high).
    A 2D grid ignores back/front."""

    left: Wall = field(default_factory=Wall)
    right: Wall = field(default_factory=Wall)
    bottom: Wall = field(default_factory=Wall)
    top: Wall = field(default_factory=Wall)
    back: Wall = field(default_factory=Wall)
    front: Wall = field(default_factory=Wall)

    @staticmethod
    def all(kind: str = "slip", band: int = 3) -> "Walls":
        w = Wall(kind, band)
        return Walls(w, w, w, w, w, w)

    @staticmethod
    def none() -> "Walls":
        return Walls.all("none", 0)

    def kernel_args(self, dim: int = 2) -> tuple[list[int], list[int]]:
        """(wall_kind, wall_band), 2 dim entries in the op's order [x_lo, x_hi, y_lo, y_hi(, z_lo, z_hi)]."""
        if dim not in (2, 3):
            raise ValueError(f"Walls.kernel_args: dim must be 2 or 3, got {dim}")
        walls = (self.left, self.right, self.bottom, self.top, self.back, self.front)[: 2 * dim]
        return [WALL_KINDS[w.kind] for w in walls], [int(w.band) for w in walls]
