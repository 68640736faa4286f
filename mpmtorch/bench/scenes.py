"""The elastic disk every benchmark and study builds: one place for its points and its particles.

Two samplings of a disk of ``radius`` at ``center`` in the unit square:
  lattice  a regular lattice of spacing dx / sqrt(ppc) (``ppc`` particles per cell, a square number), the points
           whose centre lies inside the disk: :func:`disk_points`, :func:`disk_particles` (the step benchmark's
           scene: radius 0.15, 4 per cell, ~1.2k particles on a 64-cell grid, ~4.6k on 128);
  random   ``n`` points drawn uniformly in the disk from a seeded generator, optionally sorted row by row over the
           cells: :func:`random_disk_points` (the op benchmark's and the scaling study's scene).
Positions are world units [N, 2]; every particle has density 1 and volume dx^2 / ppc (lattice).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch

from ..physics.grid import Grid
from ..physics.particles import Particles

__all__ = ["DISK_RADIUS", "PARTICLES_PER_CELL", "E_DEFAULT", "NU_DEFAULT", "disk_points", "disk_particles",
           "random_disk_points"]

DISK_RADIUS = 0.15
DISK_CENTER = (0.5, 0.5)
PARTICLES_PER_CELL = 4
E_DEFAULT, NU_DEFAULT = 1e3, 0.3


def disk_points(dx: float, radius: float = DISK_RADIUS, center: Sequence[float] = DISK_CENTER,
                ppc: int = PARTICLES_PER_CELL) -> torch.Tensor:
    """Lattice points [N, 2] float64 of spacing dx / sqrt(ppc) over the unit square that lie inside the disk."""
    k = int(round(ppc ** 0.5))
    if k * k != ppc:
        raise ValueError(f"disk_points: ppc must be a square number, got {ppc}")
    h = dx / k
    ticks = torch.arange(h / 2, 1.0, h, dtype=torch.float64)
    gx, gy = torch.meshgrid(ticks, ticks, indexing="ij")
    pts = torch.stack([gx.reshape(-1), gy.reshape(-1)], 1)
    return pts[(pts - torch.tensor(center, dtype=torch.float64)).norm(dim=1) < radius].contiguous()


def disk_particles(n_cells: int, radius: float = DISK_RADIUS, center: Sequence[float] = DISK_CENTER,
                   ppc: int = PARTICLES_PER_CELL, dtype: torch.dtype = torch.float64, E: float = E_DEFAULT,
                   nu: float = NU_DEFAULT) -> tuple[Grid, Particles]:
    """A Grid.square(n_cells) and the lattice disk on it (:func:`disk_points`), density 1, volume dx^2 / ppc."""
    grid = Grid.square(n_cells)
    pts = disk_points(grid.dx, radius, center, ppc)
    body = Particles.uniform(pts.to(dtype).contiguous(), 1.0, grid.dx ** 2 / ppc, E, nu)
    return grid, body


def random_disk_points(n: int, radius: float, center: Sequence[float] = DISK_CENTER,
                       generator: Optional[torch.Generator] = None,
                       sort_cells: Optional[int] = None) -> torch.Tensor:
    """``n`` points [n, 2] float64 uniform in the disk: radius then angle drawn from ``generator`` (seed 0 if
    None). ``sort_cells``: order them row by row over the cells of that many cells per axis, so neighbours in memory
    are neighbours in space (random order is ~4x slower at 1e6 particles: the scatter and gather leave the cache)."""
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    r = radius * torch.sqrt(torch.rand(n, generator=gen, dtype=torch.float64))
    theta = 2 * math.pi * torch.rand(n, generator=gen, dtype=torch.float64)
    x = torch.stack([center[0] + r * torch.cos(theta), center[1] + r * torch.sin(theta)], dim=1)
    if sort_cells:
        cell = torch.floor(x[:, 1] * sort_cells) * (sort_cells + 1) + torch.floor(x[:, 0] * sort_cells)
        x = x[torch.argsort(cell)]
    return x.contiguous()
