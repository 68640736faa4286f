"""The lattice sampler behind the 2D and 3D samplers (:func:`mpmtorch.shapes.sample_points`,
:func:`mpmtorch.shapes.solids.sample_points_3d`): one D-generic implementation, so the two place points by one rule.

A cubic lattice of spacing ``h = dx / ppc^(1/D)`` (``ppc`` points per grid cell of volume dx^D), points at
``lattice_origin + (i + 1/2) h``, each moved by a uniform offset in ``[-jitter h / 2, jitter h / 2]`` per axis (from a
``torch.Generator`` seeded with ``seed``: the same arguments give the same points); the points an inside test keeps.
Candidates cover the region's bounding box plus one spare layer per side, generated in chunks of whole layers along
the last axis (y in 2D, z in 3D) of at most ``SAMPLER_CHUNK_POINTS``, so the peak memory is bounded; points come
ordered by the last axis, then the one before, ..., then x.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import torch

# Lattice candidates generated per chunk by the sampler (bounds the sampler's peak memory, not its output).
SAMPLER_CHUNK_POINTS = 1 << 20
# A lattice over the shape's bounding box with more candidates than this is refused: dx is almost surely a mistake.
MAX_LATTICE_POINTS = 50_000_000


def check_positive(op: str, name: str, value) -> float:
    if not isinstance(value, (int, float)) or not math.isfinite(value) or not value > 0:
        raise ValueError(f"{op}: {name} must be a positive finite number, got {value!r}")
    return float(value)


def lattice_spacing(dx: float, ppc: float, dim: int) -> float:
    """h = dx / ppc^(1/dim) (2D: dx / sqrt(ppc), exactly as math.sqrt rounds)."""
    return dx / math.sqrt(ppc) if dim == 2 else dx / ppc ** (1.0 / dim)


def lattice_points(op: str, name: str, contains: Callable[[torch.Tensor], torch.Tensor], bbox: Sequence[float],
                   dx: float, ppc: float, jitter: float, seed: int, dtype: torch.dtype, device,
                   lattice_origin: Sequence[float]) -> torch.Tensor:
    """The lattice points [M, D] that ``contains`` keeps (module docstring); ``bbox`` is (lo_0, ..., lo_D-1, hi_0,
    ..., hi_D-1) of the region, ``name`` the region's name for messages, D = len(lattice_origin)."""
    dx = check_positive(op, "dx", dx)
    ppc = check_positive(op, "ppc", ppc)
    if not isinstance(jitter, (int, float)) or not 0.0 <= jitter <= 1.0:
        raise ValueError(f"{op}: jitter must be in [0, 1] (a fraction of the lattice spacing), got {jitter!r}")
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"{op}: dtype must be torch.float32 or torch.float64, got {dtype}")
    o = [float(v) for v in lattice_origin]
    D = len(o)
    h = lattice_spacing(dx, ppc, D)
    # Lattice indices whose (jittered) points can fall in the bounding box; one spare layer on each side.
    lo = [math.floor((bbox[a] - o[a]) / h - 0.5) - 1 for a in range(D)]
    hi = [math.ceil((bbox[a + D] - o[a]) / h - 0.5) + 1 for a in range(D)]
    n = [hi[a] - lo[a] + 1 for a in range(D)]
    total = math.prod(n)
    if total > MAX_LATTICE_POINTS:
        raise ValueError(f"{op}: dx = {dx:.3g} with ppc = {ppc:.3g} needs {total:,} lattice points over the bounding "
                         f"box of {name} (limit {MAX_LATTICE_POINTS:,}); use a larger dx or a smaller region")
    gen = torch.Generator().manual_seed(int(seed))
    coords = [(torch.arange(lo[a], hi[a] + 1, dtype=torch.float64) + 0.5) * h + o[a] for a in range(D - 1)]
    layer = math.prod(n[:-1])
    per_chunk = max(1, SAMPLER_CHUNK_POINTS // layer)
    kept = []
    for k in range(lo[-1], hi[-1] + 1, per_chunk):
        last = (torch.arange(k, min(k + per_chunk, hi[-1] + 1), dtype=torch.float64) + 0.5) * h + o[-1]
        grids = torch.meshgrid(last, *reversed(coords), indexing="ij")  # slowest axis first
        p = torch.stack([g.reshape(-1) for g in reversed(grids)], dim=1)
        if jitter > 0.0:
            p = p + (torch.rand(p.shape, generator=gen, dtype=torch.float64) - 0.5) * (jitter * h)
        kept.append(p[contains(p)])
    x = torch.cat(kept).to(dtype)
    return x if device is None else x.to(device)
