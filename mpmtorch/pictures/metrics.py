"""How close a result is to its target: mask IoU, ejected mass fraction, Chamfer distance.

Masks follow the picture convention of :mod:`mpmtorch.shapes` (bool [H, W], row 0 the top, over a world
``extent``). A particle set becomes a mask by thresholding its rendered density (:func:`mass_mask`): a pixel is
inside where ``rho >= threshold * reference_density``. For a uniformly sampled body the rendered density falls from
the rest density to 0 across its edge symmetrically, so ``threshold = 0.5`` of the rest density puts the mask's
edge on the body's edge.

Chamfer distance (:func:`chamfer_distance`) is the PyTorch3D convention, the *sum* of the two directed means:
``CD(A, B) = mean_{a in A} min_{b in B} d(a, b) + mean_{b in B} min_{a in A} d(a, b)``, with ``d`` the squared
Euclidean distance by default (``squared=False``: plain distance). Nearest neighbours are exact: in 2D through a
uniform grid of cells (a query looks at the 3 x 3 cells around it, and falls back to brute force when nothing there is
closer than a cell), otherwise by brute force; both in chunks of at most ``chunk_elements`` candidate pairs, so
memory stays O(chunk + N + M) at any size (1e5 x 1e5 uniform points: a few seconds on two CPU cores). The search runs in
float64 without autograd; the distances of the matched pairs are then recomputed in the clouds' dtype, so the result
is differentiable in both clouds (gradients flow through the matched pairs).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np
import torch

from .render import density_field
from ..shapes.primitives import Shape

__all__ = ["iou", "mass_mask", "mass_iou", "ejected_fraction", "chamfer_distance", "CHAMFER_CHUNK_ELEMENTS"]

# Candidate pairs (or, brute force, pairwise distances) evaluated at once by chamfer_distance (~8 MB of float64).
CHAMFER_CHUNK_ELEMENTS = 1 << 20
# The 2D nearest-neighbour grid aims at this many points per cell (a query looks at 9 cells).
CHAMFER_POINTS_PER_CELL = 4.0
# A grid candidate is accepted when closer than this fraction of the cell size (below 1 for rounding headroom).
CHAMFER_ACCEPT_FRACTION = 0.999
DEFAULT_MASK_THRESHOLD = 0.5
DEFAULT_MASK_PIXELS_PER_CELL = 4


def _bool_array(name: str, m) -> np.ndarray:
    a = m.detach().cpu().numpy() if isinstance(m, torch.Tensor) else np.asarray(m)
    if a.dtype != np.bool_:
        raise TypeError(f"{name} must be a boolean mask, got dtype {a.dtype}; threshold it first (e.g. rho > t)")
    return a


def iou(mask_a, mask_b) -> float:
    """Intersection over union of two boolean masks of one shape: |A & B| / |A | B|; 1.0 if both are empty."""
    a, b = _bool_array("iou: mask_a", mask_a), _bool_array("iou: mask_b", mask_b)
    if a.shape != b.shape:
        raise ValueError(f"iou: masks must have the same shape, got {list(a.shape)} and {list(b.shape)}; render "
                         f"both over one extent at one resolution")
    union = int(np.count_nonzero(a | b))
    return 1.0 if union == 0 else int(np.count_nonzero(a & b)) / union


def mass_mask(x: torch.Tensor, mass: torch.Tensor, origin: Sequence[float], dx: float, res: Sequence[int],
              order: int = 2, *, threshold: float = DEFAULT_MASK_THRESHOLD, reference_density: Optional[float] = None,
              pixels_per_cell: int = DEFAULT_MASK_PIXELS_PER_CELL, extent: Optional[Sequence[float]] = None,
              drop_outside: bool = False, backend: str = "compiled") -> np.ndarray:
    """Boolean mask [H, W] of the pixels where the rendered density reaches ``threshold * reference_density``.

    ``reference_density`` defaults to the largest density (pass the rest density ``mass / vol`` to compare frames).
    Grid and picture arguments as in :func:`mpmtorch.render.density_field`.
    """
    if not 0.0 < threshold:
        raise ValueError(f"mass_mask: threshold must be positive (a fraction of the reference density), got "
                         f"{threshold!r}")
    with torch.no_grad():
        rho = density_field(x, mass, origin, dx, res, order, pixels_per_cell=pixels_per_cell, extent=extent,
                            drop_outside=drop_outside, backend=backend)
    ref = float(rho.max()) if reference_density is None else float(reference_density)
    if not ref > 0:
        raise ValueError(f"mass_mask: reference density must be positive, got {ref} (no mass in the picture?)")
    return (rho >= threshold * ref).cpu().numpy()


def mass_iou(x_a: torch.Tensor, mass_a: torch.Tensor, x_b: torch.Tensor, mass_b: torch.Tensor,
             origin: Sequence[float], dx: float, res: Sequence[int], order: int = 2, *,
             threshold: float = DEFAULT_MASK_THRESHOLD, reference_density: Optional[float] = None,
             pixels_per_cell: int = DEFAULT_MASK_PIXELS_PER_CELL, drop_outside: bool = False,
             backend: str = "compiled") -> float:
    """IoU of two particle sets' :func:`mass_mask` on one grid and picture.

    With ``reference_density=None`` each set is thresholded against its own peak density.
    """
    kw = dict(threshold=threshold, reference_density=reference_density, pixels_per_cell=pixels_per_cell,
              drop_outside=drop_outside, backend=backend)
    return iou(mass_mask(x_a, mass_a, origin, dx, res, order, **kw), mass_mask(x_b, mass_b, origin, dx, res, order,
                                                                                **kw))


def ejected_fraction(x, mass, target, extent: Optional[Sequence[float]] = None) -> float:
    """Fraction of the total mass whose particle position lies outside ``target``.

    Args:
        x: [N, 2] positions (world units). mass: [N] masses.
        target: a :class:`mpmtorch.shapes.Shape`, or a boolean mask [H, W] (row 0 the top) covering ``extent``
        (required then); a particle is inside iff the pixel it falls in is True, and outside the extent is outside.
    """
    xt = x.detach() if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    m = mass.detach() if isinstance(mass, torch.Tensor) else torch.as_tensor(np.asarray(mass))
    if xt.dim() != 2 or xt.shape[1] != 2 or m.shape != (xt.shape[0],):
        raise ValueError(f"ejected_fraction: x must be [N, 2] and mass [N], got {list(xt.shape)} and "
                         f"{list(m.shape)}")
    total = float(m.double().sum())
    if not total > 0:
        raise ValueError(f"ejected_fraction: the total mass must be positive, got {total}")
    if isinstance(target, Shape):
        inside = target.contains(xt).cpu()
    else:
        mask = torch.from_numpy(np.ascontiguousarray(_bool_array("ejected_fraction: target", target)))
        if mask.dim() != 2:
            raise ValueError(f"ejected_fraction: a target mask must be [H, W], got {list(mask.shape)}")
        if extent is None:
            raise ValueError("ejected_fraction: a target mask needs its extent=(xmin, ymin, xmax, ymax)")
        xmin, ymin, xmax, ymax = (float(e) for e in extent)
        H, W = mask.shape
        p = xt.double().cpu()
        col = torch.floor((p[:, 0] - xmin) / (xmax - xmin) * W)
        row = torch.floor((ymax - p[:, 1]) / (ymax - ymin) * H)
        ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
        flat = (row.clamp(0, H - 1) * W + col.clamp(0, W - 1)).to(torch.int64)
        inside = ok & mask.reshape(-1)[flat]
    return float(m.double().cpu()[~inside].sum()) / total


def _brute_nearest(q: torch.Tensor, p: torch.Tensor, chunk_elements: int) -> torch.Tensor:
    """Index in p [M, D] of the nearest point of each query q [N, D], by chunks of full distance rows."""
    rows = max(1, chunk_elements // max(p.shape[0], 1))
    idx = torch.empty(q.shape[0], dtype=torch.int64, device=q.device)
    for s in range(0, q.shape[0], rows):
        d2 = torch.zeros(min(rows, q.shape[0] - s), p.shape[0], dtype=q.dtype, device=q.device)
        for k in range(q.shape[1]):  # per coordinate: much faster than a reduction over a trailing dim of 2
            d2 += (q[s:s + rows, k, None] - p[None, :, k]) ** 2
        idx[s:s + rows] = d2.argmin(1)
    return idx


def _grid_nearest(q: torch.Tensor, p: torch.Tensor, chunk_elements: int) -> torch.Tensor:
    """Exact nearest neighbours in 2D through a uniform grid of cells holding ~``CHAMFER_POINTS_PER_CELL`` points.

    A query's candidates are the points in the 3 x 3 cells around it; the best of them is the nearest overall when
    it is closer than one cell size h (every point outside the 3 x 3 block is farther than h). Queries without such
    a candidate (far from every point) fall back to the brute-force search.
    """
    n, m = q.shape[0], p.shape[0]
    lo = p.min(0).values
    ext = p.max(0).values - lo
    area = float(ext[0] * ext[1])
    h = max(math.sqrt(area * CHAMFER_POINTS_PER_CELL / m), float(ext.max()) * CHAMFER_POINTS_PER_CELL / m,
            float(torch.finfo(p.dtype).tiny) ** 0.25)
    ny = int(float(ext[1]) / h) + 1
    nx = int(float(ext[0]) / h) + 1
    pc = torch.floor((p - lo) / h).to(torch.int64).clamp_min(0)
    pid = pc[:, 0].clamp_max(nx - 1) * ny + pc[:, 1].clamp_max(ny - 1)
    pid_sorted, order = torch.sort(pid, stable=True)
    qc = torch.floor((q - lo) / h).to(torch.int64)  # may lie outside [0, nx) x [0, ny): then its cells are empty
    off = torch.tensor([[i, j] for i in (-1, 0, 1) for j in (-1, 0, 1)], device=q.device)  # [9, 2]
    cells = qc[:, None, :] + off[None]  # [N, 9, 2]
    valid = (cells[..., 0] >= 0) & (cells[..., 0] < nx) & (cells[..., 1] >= 0) & (cells[..., 1] < ny)
    cid = torch.where(valid, cells[..., 0] * ny + cells[..., 1], torch.full_like(cells[..., 0], -1))
    start = torch.searchsorted(pid_sorted, cid, right=False)
    count = torch.where(valid, torch.searchsorted(pid_sorted, cid, right=True) - start, torch.zeros_like(start))
    per_query = count.sum(1)  # [N]
    best_idx = torch.full((n,), -1, dtype=torch.int64, device=q.device)
    accept = (h * CHAMFER_ACCEPT_FRACTION) ** 2
    s = 0
    cum = per_query.cumsum(0)
    while s < n:
        # The largest run of queries from s whose candidates fit one chunk (at least one query).
        done = int(cum[s - 1]) if s > 0 else 0
        e = int(torch.searchsorted(cum, done + chunk_elements, right=True))
        e = min(max(e, s + 1), n)
        c = count[s:e].reshape(-1)  # [(e - s) * 9]
        total = int(c.sum())
        if total > 0:
            owner = torch.repeat_interleave(torch.arange(c.shape[0], device=q.device), c)  # which (query, cell)
            first = torch.cumsum(c, 0) - c
            pos = start[s:e].reshape(-1)[owner] + (torch.arange(total, device=q.device) - first[owner])
            cand = order[pos]  # [total] index into p
            qi = owner // 9  # local query index
            qq, pp = q[s:e][qi], p[cand]
            d2 = (qq[:, 0] - pp[:, 0]) ** 2 + (qq[:, 1] - pp[:, 1]) ** 2
            best = torch.full((e - s,), float("inf"), dtype=d2.dtype, device=q.device)
            best = best.scatter_reduce(0, qi, d2, reduce="amin")
            hit = d2 == best[qi]
            idx = torch.full((e - s,), m, dtype=torch.int64, device=q.device)
            idx = idx.scatter_reduce(0, qi[hit], cand[hit], reduce="amin")
            ok = best <= accept
            best_idx[s:e] = torch.where(ok, idx, torch.full_like(idx, -1))
        s = e
    miss = torch.nonzero(best_idx < 0).reshape(-1)
    if miss.numel():
        best_idx[miss] = _brute_nearest(q[miss], p, chunk_elements)
    return best_idx


def _nearest(q: torch.Tensor, p: torch.Tensor, chunk_elements: int) -> torch.Tensor:
    """Index in p [M, D] of the nearest point of each q [N, D] (ties: smallest index in 2D), without autograd."""
    q, p = q.detach().double(), p.detach().double()
    if q.shape[1] == 2:
        return _grid_nearest(q, p, chunk_elements)
    return _brute_nearest(q, p, chunk_elements)


def _distance(diff: torch.Tensor, squared: bool) -> torch.Tensor:
    d2 = (diff * diff).sum(-1)
    if squared:
        return d2
    # Double where: exact 0 (and a zero gradient, not NaN) for coincident points.
    pos = d2 > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, d2, torch.ones_like(d2))), torch.zeros_like(d2))


def chamfer_distance(a: torch.Tensor, b: torch.Tensor, *, squared: bool = True,
                     chunk_elements: int = CHAMFER_CHUNK_ELEMENTS) -> torch.Tensor:
    """Symmetric Chamfer distance (sum of the two directed means, see the module docstring) of a [N, 2], b [M, 2].

    Returns a 0-dim tensor in the clouds' dtype: squared distances (world units^2) by default, plain distances
    (world units) with ``squared=False``. Differentiable in a and b.
    """
    for name, t in (("a", a), ("b", b)):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"chamfer_distance: {name} must be a torch.Tensor, got {type(t).__name__}")
        if t.dim() != 2 or t.shape[0] == 0:
            raise ValueError(f"chamfer_distance: {name} must be a non-empty [N, D] point cloud, got "
                             f"{list(t.shape)}")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"chamfer_distance: a and b must have the same dimension, got {a.shape[1]} and "
                         f"{b.shape[1]}")
    if a.dtype != b.dtype or a.device != b.device:
        raise ValueError(f"chamfer_distance: a and b must share dtype and device, got {a.dtype}/{a.device} and "
                         f"{b.dtype}/{b.device}")
    if int(chunk_elements) < 1:
        raise ValueError(f"chamfer_distance: chunk_elements must be positive, got {chunk_elements!r}")
    with torch.no_grad():
        idx_ab = _nearest(a, b, int(chunk_elements))
        idx_ba = _nearest(b, a, int(chunk_elements))
    return _distance(a - b[idx_ab], squared).mean() + _distance(b - a[idx_ba], squared).mean()
