"""Pictures of particle sets: the mass-field rendering, ellipse splats of F, and labelled side-by-side panels.

Mass rendering (the seed report's density pictures): the particles' mass is scattered to the grid with
:func:`mpmtorch.p2g_mass`, ``m_i = sum_p N_i(x_p) m_p``, and the grid is read back at every pixel centre ``x`` with
the same B-spline basis,

    rho(x) = (1 / dx^2) sum_i N_i(x) m_i          (mass per unit area),

a smooth density that integrates to the total mass (each ``N_i`` integrates to ``dx^2``). Pixels whose stencil would
leave the grid are 0. The colour of a pixel is set by ``rho / reference_density`` (use the rest density
``mass / vol`` so frames compare): white below ``zero``, blue below ``low``, green below ``high``, red above.

Pictures follow the convention of :mod:`mpmtorch.shapes`: arrays [H, W, 3] uint8, row 0 the top (largest y), the
world rectangle ``extent = (xmin, ymin, xmax, ymax)``. Grid arrays stay [res_x, res_y]; only pixels are flipped.
"""

from __future__ import annotations

import math
import os
from typing import Optional, Sequence, Union

import numpy as np
import torch

from ..ops.functions import p2g_mass
from ..shapes.pointcloud_io import atomic_writer
from ..ops.reference import bspline_weights
from ..shapes.primitives import pixel_centers
from ..ops.stencil import margins

__all__ = [
    "DENSITY_THRESHOLDS",
    "sample_grid",
    "grid_extent",
    "density_field",
    "density_to_rgb",
    "render_mass",
    "render_colors",
    "scalar_to_rgb",
    "mask_to_rgb",
    "render_points",
    "as_rgb_array",
    "panel",
    "save_png",
]

# Fractions of the reference density that separate white | blue | green | red.
DENSITY_THRESHOLDS = {"zero": 0.02, "low": 0.3, "high": 0.8}
DENSITY_COLORS = {"zero": (255, 255, 255), "low": (40, 90, 255), "medium": (20, 170, 60), "high": (220, 30, 30)}
# Ramp for scalars (blue -> cyan -> green -> yellow -> red), evenly spaced from vmin to vmax.
SCALAR_RAMP = ((40, 60, 230), (0, 190, 230), (30, 180, 60), (240, 210, 0), (220, 30, 30))
DEFAULT_PIXELS_PER_CELL = 8
DEFAULT_POINT_WIDTH = 512
# Vertices of the polygon that stands for each particle's ellipse.
ELLIPSE_VERTICES = 12
# Margin around the points' bounding box when render_points picks the extent itself (fraction of the larger side).
AUTO_EXTENT_MARGIN = 0.05
POINT_COLOR = (30, 30, 30)
TARGET_COLOR = (255, 140, 0)
TARGET_ALPHA = 0.35
BACKGROUND = (255, 255, 255)
LABEL_FONT_PX = 14
LABEL_COLOR = (0, 0, 0)
PANEL_PAD = 6

Color = Sequence[int]


# --------------------------------------------------------------------------------------------------- mass field


def sample_grid(grid: torch.Tensor, points: torch.Tensor, origin: Sequence[float], dx: float,
                order: int = 2) -> torch.Tensor:
    """B-spline interpolation ``sum_i N_i(p) g_i`` of a nodal field ``grid`` [res_x, res_y] at ``points`` [M, 2].

    Uses the stencil of :func:`mpmtorch.reference.bspline_weights` (node i at origin + i dx). Points whose stencil
    leaves the grid (outside ``margins(order)``) get 0. Returns [M] in the grid's dtype; differentiable in ``grid``.
    """
    if grid.dim() != 2:
        raise ValueError(f"sample_grid: grid must be [res_x, res_y], got shape {list(grid.shape)}")
    if points.dim() != 2 or points.shape[1] != 2:
        raise ValueError(f"sample_grid: points must be [M, 2], got shape {list(points.shape)}")
    res = list(grid.shape)
    lo_m, hi_m = margins(order)
    p = points.to(grid.dtype)
    xi = (p - torch.as_tensor([float(o) for o in origin], dtype=grid.dtype, device=grid.device)) / float(dx)
    hi = torch.as_tensor([r - hi_m for r in res], dtype=grid.dtype, device=grid.device)
    inside = ((xi >= lo_m) & (xi < hi)).all(dim=1)  # [M]
    xi = torch.where(inside[:, None], xi, torch.full_like(xi, lo_m))  # keep outside points' indices in range
    shift, extra = (0.5, 0) if order == 2 else (0.0, -1)
    base = torch.floor(xi - shift).to(torch.int64) + extra  # [M, 2]
    w = bspline_weights(xi - base.to(grid.dtype), order)  # [M, 2, W]
    flat_grid = grid.reshape(-1)
    out = torch.zeros(p.shape[0], dtype=grid.dtype, device=grid.device)
    for a in range(w.shape[2]):
        for b in range(w.shape[2]):
            node = (base[:, 0] + a) * res[1] + (base[:, 1] + b)
            out = out + w[:, 0, a] * w[:, 1, b] * flat_grid[node]
    return torch.where(inside, out, torch.zeros_like(out))


def grid_extent(origin: Sequence[float], dx: float, res: Sequence[int]) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax) spanned by the grid's nodes: origin to origin + (res - 1) dx."""
    ox, oy = (float(o) for o in origin)
    return ox, oy, ox + (int(res[0]) - 1) * dx, oy + (int(res[1]) - 1) * dx


def _picture_size(extent, pixel: float) -> tuple[int, int]:
    xmin, ymin, xmax, ymax = extent
    return max(1, int(round((xmax - xmin) / pixel))), max(1, int(round((ymax - ymin) / pixel)))


def _inside_grid(x: torch.Tensor, origin, dx, res, order) -> torch.Tensor:
    lo_m, hi_m = margins(order)
    xi = (x - torch.as_tensor([float(o) for o in origin], dtype=x.dtype, device=x.device)) / dx
    hi = torch.as_tensor([r - hi_m for r in res], dtype=x.dtype, device=x.device)
    return ((xi >= lo_m) & (xi < hi)).all(dim=1)


def density_field(x: torch.Tensor, mass: torch.Tensor, origin: Sequence[float], dx: float, res: Sequence[int],
                  order: int = 2, *, pixels_per_cell: int = DEFAULT_PIXELS_PER_CELL,
                  extent: Optional[Sequence[float]] = None, drop_outside: bool = False,
                  backend: str = "compiled") -> torch.Tensor:
    """Density rho [H, W] (mass per unit area) at pixel centres, row 0 the top; see the module docstring.

    Args:
        x: [N, 2] positions (world units). mass: [N] masses. origin, dx, res, order: the grid to scatter to.
        pixels_per_cell: pixels per dx along each axis. extent: the world rectangle pictured (default
        :func:`grid_extent`). drop_outside: leave out particles whose stencil leaves the grid instead of raising
        the ops' ValueError. backend: passed to :func:`mpmtorch.p2g_mass` ("compiled" or "reference").
    Differentiable in x and mass. H, W = extent size / (dx / pixels_per_cell), rounded.
    """
    if int(pixels_per_cell) != pixels_per_cell or pixels_per_cell < 1:
        raise ValueError(f"density_field: pixels_per_cell must be a positive integer, got {pixels_per_cell!r}")
    if drop_outside:
        keep = _inside_grid(x.detach(), origin, float(dx), [int(r) for r in res], order)
        x, mass = x[keep].contiguous(), mass[keep].contiguous()
    grid_mass = p2g_mass(x.contiguous(), mass.contiguous(), origin, dx, res, order, backend=backend)  # [res_x, res_y]
    extent = grid_extent(origin, dx, res) if extent is None else tuple(float(e) for e in extent)
    W, H = _picture_size(extent, float(dx) / int(pixels_per_cell))
    centres = pixel_centers(extent, W, H, dtype=x.dtype).to(x.device)  # [H, W, 2]
    rho = sample_grid(grid_mass, centres.reshape(-1, 2), origin, dx, order) / (float(dx) ** 2)
    return rho.reshape(H, W)


def _thresholds(zero, low, high) -> tuple[float, float, float]:
    if not (0.0 <= zero <= low <= high):
        raise ValueError(f"density thresholds must satisfy 0 <= zero <= low <= high (fractions of the reference "
                         f"density), got zero={zero}, low={low}, high={high}")
    return float(zero), float(low), float(high)


def density_to_rgb(rho, reference_density: float, *, zero: float = DENSITY_THRESHOLDS["zero"],
                   low: float = DENSITY_THRESHOLDS["low"], high: float = DENSITY_THRESHOLDS["high"]) -> np.ndarray:
    """Colour a density [H, W] by ``f = rho / reference_density``: white f < zero, blue f < low, green f < high,
    red otherwise. Returns uint8 [H, W, 3]."""
    if not (isinstance(reference_density, (int, float)) and reference_density > 0 and math.isfinite(reference_density)):
        raise ValueError(f"density_to_rgb: reference_density must be a positive finite number (e.g. the rest density "
                         f"mass / vol), got {reference_density!r}")
    zero, low, high = _thresholds(zero, low, high)
    r = rho.detach().cpu().numpy() if isinstance(rho, torch.Tensor) else np.asarray(rho)
    f = r.astype(np.float64) / float(reference_density)
    out = np.empty(f.shape + (3,), dtype=np.uint8)
    out[...] = DENSITY_COLORS["high"]
    out[f < high] = DENSITY_COLORS["medium"]
    out[f < low] = DENSITY_COLORS["low"]
    out[f < zero] = DENSITY_COLORS["zero"]
    return out


def render_mass(x: torch.Tensor, mass: torch.Tensor, origin: Sequence[float], dx: float, res: Sequence[int],
                order: int = 2, *, reference_density: Optional[float] = None,
                zero: float = DENSITY_THRESHOLDS["zero"], low: float = DENSITY_THRESHOLDS["low"],
                high: float = DENSITY_THRESHOLDS["high"], pixels_per_cell: int = DEFAULT_PIXELS_PER_CELL,
                extent: Optional[Sequence[float]] = None, drop_outside: bool = False,
                backend: str = "compiled") -> np.ndarray:
    """The mass rendering: :func:`density_field` coloured by :func:`density_to_rgb`, uint8 [H, W, 3], y up.

    ``reference_density`` defaults to the largest density in the picture; pass the rest density so that colours
    mean the same in every frame.
    """
    with torch.no_grad():
        rho = density_field(x, mass, origin, dx, res, order, pixels_per_cell=pixels_per_cell, extent=extent,
                            drop_outside=drop_outside, backend=backend)
    if reference_density is None:
        peak = float(rho.max()) if rho.numel() else 0.0
        reference_density = peak if peak > 0 else 1.0
    return density_to_rgb(rho, reference_density, zero=zero, low=low, high=high)


def render_colors(x: torch.Tensor, mass: torch.Tensor, color: torch.Tensor, origin: Sequence[float], dx: float,
                  res: Sequence[int], order: int = 2, *, reference_density: Optional[float] = None,
                  pixels_per_cell: int = DEFAULT_PIXELS_PER_CELL, extent: Optional[Sequence[float]] = None,
                  drop_outside: bool = False, backend: str = "compiled") -> np.ndarray:
    """The colour rendering of particles that carry paint (report §6.5): uint8 [H, W, 3], y up.

    Each pixel shows the mass-weighted mean colour of the particles there, ``sum_p N m_p c_p / sum_p N m_p`` (the
    same B-spline field as :func:`density_field`, one per channel), over white paper in proportion to the density
    ``rho / reference_density`` (clipped to 1; default: the picture's largest density), so thin paint is pale.
    x [N, 2], mass [N], color [N, 3] RGB in [0, 1].
    """
    if not isinstance(color, torch.Tensor) or color.dim() != 2 or color.shape[1] != 3 or color.shape[0] != x.shape[0]:
        raise ValueError(f"render_colors: color must be an [{x.shape[0]}, 3] tensor")
    with torch.no_grad():
        m = mass.detach().to(x.dtype)
        kw = dict(pixels_per_cell=pixels_per_cell, extent=extent, drop_outside=drop_outside, backend=backend)
        rho = density_field(x.detach(), m, origin, dx, res, order, **kw)
        ink = torch.stack([density_field(x.detach(), m * (1.0 - color[:, k].to(x.dtype)), origin, dx, res, order,
                                         **kw) for k in range(3)], -1)  # [H, W, 3]
    if reference_density is None:
        peak = float(rho.max()) if rho.numel() else 0.0
        reference_density = peak if peak > 0 else 1.0
    # The mean ink of the paint there, laid on with opacity rho / reference_density.
    mean_ink = ink / rho.clamp_min(1e-300)[..., None]
    cover = (rho / float(reference_density)).clamp(0.0, 1.0)[..., None]
    rgb = 1.0 - (mean_ink * cover).clamp(0.0, 1.0)
    return (rgb.cpu().numpy() * 255.0 + 0.5).astype(np.uint8)


# --------------------------------------------------------------------------------------------------- points


def scalar_to_rgb(values, vmin: Optional[float] = None, vmax: Optional[float] = None) -> np.ndarray:
    """Colours uint8 [N, 3] of scalars [N] on the ``SCALAR_RAMP`` (blue low to red high), clipped to [vmin, vmax]."""
    v = values.detach().cpu().numpy() if isinstance(values, torch.Tensor) else np.asarray(values)
    v = v.astype(np.float64).reshape(-1)
    lo = float(np.nanmin(v)) if vmin is None and v.size else float(vmin or 0.0)
    hi = float(np.nanmax(v)) if vmax is None and v.size else float(vmax if vmax is not None else 1.0)
    t = np.clip((v - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.zeros_like(v)
    t = np.nan_to_num(t, nan=0.0)
    ramp = np.asarray(SCALAR_RAMP, dtype=np.float64)
    s = t * (len(ramp) - 1)
    i = np.minimum(np.floor(s).astype(np.int64), len(ramp) - 2)
    frac = (s - i)[:, None]
    return np.round(ramp[i] * (1.0 - frac) + ramp[i + 1] * frac).astype(np.uint8)


def mask_to_rgb(mask, color: Color = (0, 0, 0), background: Color = BACKGROUND) -> np.ndarray:
    """A boolean mask [H, W] as a picture uint8 [H, W, 3]: ``color`` inside, ``background`` outside."""
    m = np.asarray(mask.detach().cpu().numpy() if isinstance(mask, torch.Tensor) else mask, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"mask_to_rgb: mask must be [H, W], got shape {list(m.shape)}")
    out = np.empty(m.shape + (3,), dtype=np.uint8)
    out[...] = background
    out[m] = color
    return out


def _np2(name: str, t, trailing: tuple) -> np.ndarray:
    a = t.detach().cpu().numpy() if isinstance(t, torch.Tensor) else np.asarray(t)
    a = a.astype(np.float64)
    if a.ndim != 1 + len(trailing) or tuple(a.shape[1:]) != trailing:
        raise ValueError(f"render_points: {name} must have shape [N, {', '.join(map(str, trailing))}], "
                         f"got {list(a.shape)}")
    return a


def render_points(x, F=None, *, extent: Optional[Sequence[float]] = None, width: int = DEFAULT_POINT_WIDTH,
                  radius: Optional[float] = None, values=None, vmin: Optional[float] = None,
                  vmax: Optional[float] = None, color: Color = POINT_COLOR, background: Color = BACKGROUND,
                  target_mask=None, target_points=None, target_color: Color = TARGET_COLOR,
                  target_alpha: float = TARGET_ALPHA, target_radius: Optional[float] = None):
    """Each particle as the ellipse its F makes of a circle of ``radius``: ``x_p + F_p r (cos t, sin t)``.

    Args:
        x: [N, 2] positions (world units). F: [N, 2, 2] deformation gradients (None: circles).
        extent: world rectangle pictured (default: the points' bounding box plus a 5% margin).
        width: picture width in pixels; the height follows the extent's aspect ratio.
        radius: circle radius (world units) before F; default half the mean spacing, sqrt(bbox area / N) / 2.
        values: optional scalars [N] coloured by :func:`scalar_to_rgb` (vmin, vmax) instead of ``color``.
        target_mask: optional bool [H', W'] mask over the same extent (resized to the picture if needed), or
        target_points: optional [M, 2] positions; either is drawn over the particles in ``target_color`` with
        opacity ``target_alpha``; target points as dots of ``target_radius`` (world units; default ``radius``).
    Returns: an RGB ``PIL.Image`` (y up).
    """
    from PIL import Image, ImageDraw

    p = _np2("x", x, (2,))
    n = p.shape[0]
    Fm = np.broadcast_to(np.eye(2), (n, 2, 2)) if F is None else _np2("F", F, (2, 2))
    if Fm.shape[0] != n:
        raise ValueError(f"render_points: F must have {n} rows like x, got {Fm.shape[0]}")
    tp = None if target_points is None else _np2("target_points", target_points, (2,))
    if not 0.0 <= target_alpha <= 1.0:
        raise ValueError(f"render_points: target_alpha must be in [0, 1], got {target_alpha!r}")
    if extent is None:
        allp = p if tp is None else np.concatenate([p, tp])
        if allp.shape[0] == 0:
            raise ValueError("render_points: no points and no extent; pass extent=(xmin, ymin, xmax, ymax)")
        lo, hi = allp.min(0), allp.max(0)
        span = max(float((hi - lo).max()), 1e-12)
        m = AUTO_EXTENT_MARGIN * span
        extent = (lo[0] - m, lo[1] - m, hi[0] + m, hi[1] + m)
    xmin, ymin, xmax, ymax = (float(e) for e in extent)
    if not (xmax > xmin and ymax > ymin):
        raise ValueError(f"render_points: extent must have xmax > xmin and ymax > ymin, got {extent!r}")
    W = int(width)
    if W < 1:
        raise ValueError(f"render_points: width must be a positive number of pixels, got {width!r}")
    scale = W / (xmax - xmin)  # pixels per world unit
    H = max(1, int(round((ymax - ymin) * scale)))
    if radius is None:
        area = (xmax - xmin) * (ymax - ymin) if n < 2 else max(float(np.prod(p.max(0) - p.min(0))), 1e-300)
        radius = 0.5 * math.sqrt(area / max(n, 1))
    if values is not None:
        colors = scalar_to_rgb(values, vmin, vmax)
        if colors.shape[0] != n:
            raise ValueError(f"render_points: values must have {n} entries like x, got {colors.shape[0]}")
    img = Image.new("RGB", (W, H), tuple(background))
    draw = ImageDraw.Draw(img)
    t = np.linspace(0.0, 2.0 * math.pi, ELLIPSE_VERTICES, endpoint=False)
    circle = radius * np.stack([np.cos(t), np.sin(t)], axis=1)  # [K, 2]
    outline = p[:, None, :] + np.einsum("nab,kb->nka", Fm, circle)  # [N, K, 2]
    # Continuous picture coordinates have pixel corners at integers; PIL's have pixel centres there.
    px = (outline[..., 0] - xmin) * scale - 0.5
    py = (ymax - outline[..., 1]) * scale - 0.5
    for k in range(n):
        fill = tuple(int(c) for c in colors[k]) if values is not None else tuple(color)
        draw.polygon(list(zip(px[k].tolist(), py[k].tolist())), fill=fill)
    if target_mask is None and tp is None:
        return img
    overlay = Image.new("RGBA", (W, H), (0, 0, 0, 0))
    rgba = tuple(target_color[:3]) + (int(round(255 * target_alpha)),)
    if target_mask is not None:
        m = np.asarray(target_mask.detach().cpu().numpy() if isinstance(target_mask, torch.Tensor) else target_mask,
                       dtype=bool)
        if m.ndim != 2:
            raise ValueError(f"render_points: target_mask must be [H, W], got shape {list(m.shape)}")
        mimg = Image.fromarray(m.astype(np.uint8) * 255, "L")
        if mimg.size != (W, H):
            mimg = mimg.resize((W, H), Image.NEAREST)
        overlay.paste(Image.new("RGBA", (W, H), rgba), (0, 0), mimg)
    if tp is not None:
        od = ImageDraw.Draw(overlay)
        r = max((radius if target_radius is None else target_radius) * scale, 0.5)
        for qx, qy in zip(((tp[:, 0] - xmin) * scale - 0.5).tolist(), ((ymax - tp[:, 1]) * scale - 0.5).tolist()):
            od.ellipse([qx - r, qy - r, qx + r, qy + r], fill=rgba)
    return Image.alpha_composite(img.convert("RGBA"), overlay).convert("RGB")


# --------------------------------------------------------------------------------------------------- panels, files


def as_rgb_array(image) -> np.ndarray:
    """A picture as uint8 [H, W, 3]: a PIL image, or an array / tensor [H, W], [H, W, 3] or [H, W, 4] (uint8, or
    float in [0, 1])."""
    from PIL import Image

    if isinstance(image, Image.Image):
        return np.asarray(image.convert("RGB"))
    a = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    if a.dtype == np.bool_:
        a = a.astype(np.uint8) * 255
    elif a.dtype != np.uint8:
        if not np.issubdtype(a.dtype, np.floating):
            raise ValueError(f"a picture array must be uint8 or float in [0, 1], got {a.dtype}")
        a = np.round(np.clip(np.nan_to_num(a), 0.0, 1.0) * 255).astype(np.uint8)
    if a.ndim == 2:
        a = np.stack([a, a, a], axis=-1)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ValueError(f"a picture must be [H, W], [H, W, 3] or [H, W, 4], got shape {list(a.shape)}")
    return np.ascontiguousarray(a[..., :3])


def _label_font():
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=LABEL_FONT_PX)
    except (TypeError, OSError, AttributeError):
        return ImageFont.load_default()


def panel(images: Sequence, labels: Optional[Sequence[str]] = None, *, height: Optional[int] = None,
          pad: int = PANEL_PAD, background: Color = BACKGROUND, label_color: Color = LABEL_COLOR):
    """Pictures side by side (e.g. initial | target | result), each scaled to one ``height`` (default: the tallest)
    with its aspect kept, with a small text label above each. Returns an RGB ``PIL.Image``."""
    from PIL import Image, ImageDraw

    if len(images) == 0:
        raise ValueError("panel: needs at least one picture")
    if labels is not None and len(labels) != len(images):
        raise ValueError(f"panel: got {len(images)} pictures but {len(labels)} labels; give one label per picture")
    pics = [Image.fromarray(as_rgb_array(im)) for im in images]
    H = int(height) if height is not None else max(p.height for p in pics)
    scaled = [p if p.height == H else p.resize((max(1, round(p.width * H / p.height)), H), Image.NEAREST)
              for p in pics]
    font = _label_font()
    label_h = 0
    if labels is not None:
        probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
        label_h = max(probe.textbbox((0, 0), str(t) or " ", font=font)[3] for t in labels) + pad
    total_w = sum(p.width for p in scaled) + pad * (len(scaled) + 1)
    out = Image.new("RGB", (total_w, H + label_h + 2 * pad), tuple(background))
    draw = ImageDraw.Draw(out)
    left = pad
    for k, p in enumerate(scaled):
        out.paste(p, (left, pad + label_h))
        if labels is not None:
            tw = draw.textbbox((0, 0), str(labels[k]), font=font)[2]
            draw.text((left + (p.width - tw) / 2, pad // 2), str(labels[k]), fill=tuple(label_color), font=font)
        left += p.width + pad
    return out


def save_png(image, path: Union[str, os.PathLike]) -> None:
    """Write a picture (PIL image or array, see :func:`as_rgb_array`) as PNG at ``path``, atomically."""
    from PIL import Image

    img = image if isinstance(image, Image.Image) else Image.fromarray(as_rgb_array(image))
    with atomic_writer(path) as f:
        img.save(f, format="PNG")
