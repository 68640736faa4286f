"""Pictures of 3D particle sets: projected mass density (the report's mass rendering carried to 3D), lit point
splats, three orthographic views side by side, and turntable animations.

Views. A view is a rotation ``Rv`` [3, 3] whose rows are the picture's right, up and toward-the-viewer directions
in world coordinates; camera coordinates are ``y = Rv (x - center)``, the picture shows ``(y0, y1)`` in the square
``[-half_width, half_width]^2`` (orthographic), row 0 the top. World y is up (gravity along -y, as in 2D).
``VIEWS``: "front" looks along -z (right x, up y), "side" along -x (right -z, up y), "top" along -y (right x,
up -z). :func:`turntable_view` turns the front view about the up axis, tilted by an elevation.

Projected density (:func:`projected_density`): the column mass per unit area seen along the view,
``Sigma(u) = integral rho(u, depth) d depth``. Scattering the 3D masses to B-spline nodes and summing along depth is
the same as scattering the projected positions ``(y0, y1)`` with the 2D basis (a B-spline integrates to one along
depth), so it is the 2D density of :mod:`mpmtorch.pictures.render` of the projected particles (``p2g_mass`` on a
camera-plane grid of spacing ``dx``, read back at pixel centres with the same basis): smooth, and it integrates to
the total mass. (When the 3D ``p2g_mass`` lands, a 3D grid summed along an axis gives the same picture.)
Colours follow the 2D rule of :func:`mpmtorch.pictures.render.density_to_rgb` applied to
``Sigma / reference`` (white, blue, green, red); pass ``reference = rest density * a thickness`` (e.g.
:func:`column_reference` of the initial body) so that colours mean the same in every frame and view.

Lit points (:func:`render_points_3d`): each particle is a disc of ``radius`` (world units) drawn with a z-buffer,
shaded by Lambert's law with a normal estimated from the density gradient, ``n = -grad rho / |grad rho|`` (the
gradient of the 3D B-spline density at the particle), so the surface of a body reads as a lit shape.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np
import torch

from ..ops import reference
from ..ops.functions import p2g_mass
from ..shapes.primitives import pixel_centers
from .render import (BACKGROUND, DENSITY_THRESHOLDS, _inside_grid, density_to_rgb, panel, sample_grid,
                     scalar_to_rgb)

__all__ = [
    "VIEWS",
    "view_rotation",
    "turntable_view",
    "frame_of",
    "projected_density",
    "column_reference",
    "render_density_3d",
    "render_views_3d",
    "point_normals",
    "render_points_3d",
    "turntable_frames",
]

VIEWS = {
    "front": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
    "side": ((0.0, 0.0, -1.0), (0.0, 1.0, 0.0), (1.0, 0.0, 0.0)),
    "top": ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0)),
}
# Margin of the automatic framing around the points' bounding sphere (fraction of its radius).
FRAME_MARGIN = 0.08
DEFAULT_PIXELS = 256
DEFAULT_ELEVATION_DEG = 20.0
POINT_BASE_COLOR = (230, 150, 60)
# Lambert shading: ambient + diffuse * max(0, n . light), light in camera coordinates (upper left, toward viewer).
AMBIENT = 0.25
DIFFUSE = 0.75
LIGHT_DIRECTION = (-0.4, 0.6, 0.7)


def _as_x(x, op: str) -> torch.Tensor:
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x, dtype=np.float64))
    if t.dim() != 2 or t.shape[1] != 3:
        raise ValueError(f"{op}: x must have shape [N, 3], got {list(t.shape)}")
    return t.detach()


def view_rotation(view) -> torch.Tensor:
    """A view as a float64 rotation [3, 3] (rows right, up, toward the viewer): a name of ``VIEWS`` or a matrix."""
    if isinstance(view, str):
        if view not in VIEWS:
            raise ValueError(f"view must be one of {sorted(VIEWS)} or a [3, 3] rotation, got {view!r}")
        return torch.tensor(VIEWS[view], dtype=torch.float64)
    R = torch.as_tensor(np.asarray(view, dtype=np.float64))
    if R.shape != (3, 3) or not torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-9) or \
            float(torch.linalg.det(R)) < 0:
        raise ValueError(f"a view matrix must be a [3, 3] rotation (orthonormal rows, det +1), got {view!r}")
    return R


def turntable_view(angle_deg: float, elevation_deg: float = DEFAULT_ELEVATION_DEG) -> torch.Tensor:
    """The front view turned by ``angle_deg`` about the world up axis (y), then tilted down by ``elevation_deg``."""
    a, e = math.radians(angle_deg), math.radians(elevation_deg)
    turn = torch.tensor([[math.cos(a), 0.0, -math.sin(a)], [0.0, 1.0, 0.0], [math.sin(a), 0.0, math.cos(a)]],
                        dtype=torch.float64)
    tilt = torch.tensor([[1.0, 0.0, 0.0], [0.0, math.cos(e), -math.sin(e)], [0.0, math.sin(e), math.cos(e)]],
                        dtype=torch.float64)
    return tilt @ turn


def frame_of(x, margin: float = FRAME_MARGIN) -> tuple[tuple[float, float, float], float]:
    """(center, half_width) that keep every point of x [N, 3] in the picture from any view: the centre of the
    bounding box and its half diagonal, plus ``margin``."""
    p = _as_x(x, "frame_of").to(torch.float64)
    if p.shape[0] == 0:
        raise ValueError("frame_of: no points; pass center and half_width")
    lo, hi = p.min(0).values, p.max(0).values
    c = 0.5 * (lo + hi)
    r = float(((p - c) ** 2).sum(1).sqrt().max())
    return tuple(float(v) for v in c), max(r, 1e-12) * (1.0 + margin)


def _camera(x, view, center) -> torch.Tensor:
    R = view_rotation(view).to(dtype=x.dtype, device=x.device)
    c = torch.as_tensor([float(v) for v in center], dtype=x.dtype, device=x.device)
    return (x - c) @ R.T


def projected_density(x, mass, view="front", *, dx: float, center: Optional[Sequence[float]] = None,
                      half_width: Optional[float] = None, pixels: int = DEFAULT_PIXELS, order: int = 2,
                      backend: str = "compiled") -> torch.Tensor:
    """Column density Sigma [pixels, pixels] (mass per unit area, row 0 the top) of x [N, 3], mass [N] seen along
    ``view``, on the square of ``half_width`` about ``center`` (default :func:`frame_of`); ``dx`` is the B-spline
    grid spacing (world units, e.g. the simulation's dx). Differentiable in x and mass."""
    op = "projected_density"
    x = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x, dtype=np.float64))
    if x.dim() != 2 or x.shape[1] != 3:
        raise ValueError(f"{op}: x must have shape [N, 3], got {list(x.shape)}")
    if mass.shape != (x.shape[0],):
        raise ValueError(f"{op}: mass must have shape [{x.shape[0]}], got {list(mass.shape)}")
    if not (isinstance(dx, (int, float)) and dx > 0 and math.isfinite(dx)):
        raise ValueError(f"{op}: dx must be a positive finite number, got {dx!r}")
    if center is None or half_width is None:
        c0, h0 = frame_of(x)
        center = c0 if center is None else center
        half_width = h0 if half_width is None else half_width
    half = float(half_width)
    if int(pixels) != pixels or pixels < 1:
        raise ValueError(f"{op}: pixels must be a positive integer, got {pixels!r}")
    uv = _camera(x, view, center)[:, :2].contiguous()
    # Camera-plane grid covering the square plus the stencil margin, nodes at origin + i dx.
    pad = 3 * dx
    n_nodes = int(math.ceil((2 * half + 2 * pad) / dx)) + 1
    origin = (-half - pad, -half - pad)
    res = (n_nodes, n_nodes)
    keep = _inside_grid(uv.detach(), origin, float(dx), res, order)  # particles outside the picture's reach
    grid_mass = p2g_mass(uv[keep].contiguous(), mass[keep].contiguous(), origin, float(dx), res, order,
                         backend=backend)
    centres = pixel_centers((-half, -half, half, half), int(pixels), int(pixels), dtype=x.dtype).to(x.device)
    rho = sample_grid(grid_mass, centres.reshape(-1, 2), origin, float(dx), order) / (float(dx) ** 2)
    return rho.reshape(int(pixels), int(pixels))


def column_reference(rest_density: float, thickness: float) -> float:
    """The column density ``rest_density * thickness`` (mass per unit area) that :func:`render_density_3d` calls
    "full" (the 2D colour rule's 1): a body of that density and thickness along the view reads red."""
    if not (rest_density > 0 and thickness > 0):
        raise ValueError(f"column_reference: rest_density and thickness must be positive, got {rest_density}, "
                         f"{thickness}")
    return float(rest_density) * float(thickness)


def render_density_3d(x, mass, view="front", *, dx: float, reference_column_density: Optional[float] = None,
                      center: Optional[Sequence[float]] = None, half_width: Optional[float] = None,
                      pixels: int = DEFAULT_PIXELS, order: int = 2, zero: float = DENSITY_THRESHOLDS["zero"],
                      low: float = DENSITY_THRESHOLDS["low"], high: float = DENSITY_THRESHOLDS["high"],
                      backend: str = "compiled") -> np.ndarray:
    """The projected mass rendering uint8 [pixels, pixels, 3]: :func:`projected_density` coloured by the 2D rule.
    ``reference_column_density`` defaults to the picture's peak (pass one value for all frames and views)."""
    with torch.no_grad():
        sigma = projected_density(x, mass, view, dx=dx, center=center, half_width=half_width, pixels=pixels,
                                  order=order, backend=backend)
    if reference_column_density is None:
        peak = float(sigma.max()) if sigma.numel() else 0.0
        reference_column_density = peak if peak > 0 else 1.0
    return density_to_rgb(sigma, reference_column_density, zero=zero, low=low, high=high)


def _peak_column_density(x, mass, views, dx, kwargs) -> float:
    """The largest projected density over ``views``: one colour reference for a set of pictures."""
    opts = {k: kwargs[k] for k in ("center", "half_width", "pixels", "order", "backend") if k in kwargs}
    with torch.no_grad():
        peaks = [float(projected_density(x, mass, v, dx=dx, **opts).max()) for v in views]
    return max(max(peaks), 1e-300)


def render_views_3d(x, mass, *, dx: float, views: Sequence = ("front", "side", "top"),
                    labels: Optional[Sequence[str]] = None, kind: str = "density", **kwargs):
    """Three (or any number of) orthographic views side by side with labels, one framing for all: a ``PIL.Image``.
    ``kind`` is "density" (:func:`render_density_3d`) or "points" (:func:`render_points_3d`)."""
    if kind not in ("density", "points"):
        raise ValueError(f"render_views_3d: kind must be 'density' or 'points', got {kind!r}")
    if kwargs.get("center") is None or kwargs.get("half_width") is None:
        c, h = frame_of(x)
        kwargs["center"] = c if kwargs.get("center") is None else kwargs["center"]
        kwargs["half_width"] = h if kwargs.get("half_width") is None else kwargs["half_width"]
    if kind == "points" and kwargs.get("normals") is None:  # one estimate for every view
        m = torch.ones(x.shape[0], dtype=torch.float64) if mass is None else mass
        kwargs["normals"] = point_normals(x, m, dx, kwargs.get("order", 2))
    if kind == "density" and kwargs.get("reference_column_density") is None:
        kwargs["reference_column_density"] = _peak_column_density(x, mass, views, dx, kwargs)
    pics = []
    for v in views:
        if kind == "density":
            pics.append(render_density_3d(x, mass, v, dx=dx, **kwargs))
        else:
            pics.append(render_points_3d(x, mass, v, dx=dx, **kwargs))
    names = labels if labels is not None else [v if isinstance(v, str) else f"view {k}" for k, v in enumerate(views)]
    return panel(pics, list(names))


# --------------------------------------------------------------------------------------------------- lit points


def point_normals(x, mass, dx: float, order: int = 2) -> torch.Tensor:
    """Unit outward normals [N, 3] (float64) from the density gradient: the particles' mass scattered to a 3D grid of
    spacing ``dx`` (pure-torch ``p2g_mass``), differentiated by central differences and read back at each particle
    with the same B-spline basis; n = -grad rho / |grad rho| (zero where the gradient vanishes)."""
    p = _as_x(x, "point_normals").to(torch.float64)
    m = mass.detach().to(torch.float64)
    lo = p.min(0).values - 4 * dx
    res = [int(v) for v in torch.ceil((p.max(0).values + 4 * dx - lo) / dx).tolist()]
    grid = reference.p2g_mass(p, m, lo.tolist(), float(dx), res, order)  # [rx, ry, rz]
    grads = torch.gradient(grid, spacing=float(dx))  # three [rx, ry, rz]
    s = reference._Stencil("point_normals", p, lo.tolist(), float(dx), res, order)
    g = torch.stack([(s.w * gr.reshape(-1)[s.flat]).sum(1) for gr in grads], 1)  # [N, 3]
    norm = g.norm(dim=1, keepdim=True)
    return torch.where(norm > 0, -g / norm.clamp(min=1e-300), torch.zeros_like(g))


def render_points_3d(x, mass=None, view="front", *, dx: Optional[float] = None, radius: Optional[float] = None,
                     center: Optional[Sequence[float]] = None, half_width: Optional[float] = None,
                     pixels: int = DEFAULT_PIXELS, values=None, vmin: Optional[float] = None,
                     vmax: Optional[float] = None, color=POINT_BASE_COLOR, background=BACKGROUND,
                     normals: Optional[torch.Tensor] = None, order: int = 2, **_ignored) -> np.ndarray:
    """Particles as lit discs, uint8 [pixels, pixels, 3] (row 0 the top): z-buffered (the nearest disc wins a
    pixel), Lambert-shaded with :func:`point_normals` (mass defaults to ones; ``dx`` to the mean spacing).

    Args:
        x: [N, 3] positions. mass: [N] masses (for the normals). view, center, half_width: module docstring.
        radius: disc radius (world units), default 0.6 dx. values: optional scalars [N] coloured by
        :func:`mpmtorch.pictures.render.scalar_to_rgb` instead of ``color``. normals: [N, 3] to skip the estimate.
    """
    op = "render_points_3d"
    p = _as_x(x, op).to(torch.float64)
    n = p.shape[0]
    m = torch.ones(n, dtype=torch.float64) if mass is None else mass.detach().to(torch.float64)
    if center is None or half_width is None:
        c0, h0 = frame_of(p)
        center = c0 if center is None else center
        half_width = h0 if half_width is None else half_width
    half = float(half_width)
    if dx is None:
        bbox_vol = float(torch.prod(p.max(0).values - p.min(0).values).clamp(min=1e-300)) if n > 1 else 1.0
        dx = 2.0 * (bbox_vol / max(n, 1)) ** (1.0 / 3.0)
    r = 0.6 * dx if radius is None else float(radius)
    img = np.empty((pixels, pixels, 3), dtype=np.uint8)
    img[...] = background
    if n == 0:
        return img
    nrm = point_normals(p, m, dx, order) if normals is None else normals.detach().to(torch.float64)
    Rv = view_rotation(view)
    y = (_camera(p, Rv, center)).numpy()
    nc = (nrm @ Rv.T).numpy()
    light = np.asarray(LIGHT_DIRECTION, dtype=np.float64)
    light = light / np.linalg.norm(light)
    lambert = AMBIENT + DIFFUSE * np.clip(nc @ light, 0.0, 1.0)
    base = (scalar_to_rgb(values, vmin, vmax).astype(np.float64) if values is not None
            else np.broadcast_to(np.asarray(color, dtype=np.float64), (n, 3)))
    shade = np.clip(base * lambert[:, None], 0, 255).astype(np.uint8)
    scale = pixels / (2 * half)  # pixels per world unit
    col = (y[:, 0] + half) * scale - 0.5
    row = (half - y[:, 1]) * scale - 0.5
    rp = max(r * scale, 0.5)
    k = int(math.ceil(rp))
    du, dv = np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1), indexing="xy")
    disc = (du ** 2 + dv ** 2) <= rp ** 2 + 0.25
    du, dv = du[disc], dv[disc]  # [S]
    cc = np.rint(col)[:, None].astype(np.int64) + du[None]
    rr = np.rint(row)[:, None].astype(np.int64) + dv[None]
    depth = np.broadcast_to(-y[:, 2:3], cc.shape)  # smaller = nearer (toward the viewer is +y2)
    owner = np.broadcast_to(np.arange(n)[:, None], cc.shape)
    ok = (cc >= 0) & (cc < pixels) & (rr >= 0) & (rr < pixels)
    pix = (rr * pixels + cc)[ok]
    depth, owner = depth[ok], owner[ok]
    order_ = np.lexsort((depth, pix))  # by pixel, nearest first
    pix, owner = pix[order_], owner[order_]
    first = np.ones(pix.shape[0], dtype=bool)
    first[1:] = pix[1:] != pix[:-1]
    flat = img.reshape(-1, 3)
    flat[pix[first]] = shade[owner[first]]
    return img


# --------------------------------------------------------------------------------------------------- animation


def turntable_frames(x, mass, *, dx: float, frames: int = 24, elevation_deg: float = DEFAULT_ELEVATION_DEG,
                     kind: str = "density", **kwargs) -> list[np.ndarray]:
    """Pictures uint8 [H, W, 3] of x [N, 3] seen from ``frames`` angles evenly around the up axis, one framing and
    one colour reference for all; write them with :func:`mpmtorch.pictures.animation.write_gif`."""
    if int(frames) != frames or frames < 1:
        raise ValueError(f"turntable_frames: frames must be a positive integer, got {frames!r}")
    if kind not in ("density", "points"):
        raise ValueError(f"turntable_frames: kind must be 'density' or 'points', got {kind!r}")
    c, h = frame_of(x)
    kwargs["center"] = c if kwargs.get("center") is None else kwargs["center"]
    kwargs["half_width"] = h if kwargs.get("half_width") is None else kwargs["half_width"]
    views = [turntable_view(360.0 * k / frames, elevation_deg) for k in range(int(frames))]
    if kind == "points":
        p = _as_x(x, "turntable_frames").to(torch.float64)
        m = torch.ones(p.shape[0], dtype=torch.float64) if mass is None else mass.detach().to(torch.float64)
        kwargs.setdefault("normals", point_normals(p, m, dx, kwargs.get("order", 2)))
        return [render_points_3d(p, m, v, dx=dx, **kwargs) for v in views]
    if kwargs.get("reference_column_density") is None:
        kwargs["reference_column_density"] = _peak_column_density(x, mass, views[:1], dx, kwargs)
    return [render_density_3d(x, mass, v, dx=dx, **kwargs) for v in views]
