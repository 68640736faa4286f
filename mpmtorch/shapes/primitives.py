"""Built-in 2D shapes as inside tests, and the lattice sampler that turns a shape into particles.

A :class:`Shape` is a region of the plane given by ``contains(points [M, 2]) -> bool [M]`` and an axis-aligned
bounding box, in world units. Each built-in shape is defined once in a *normalized frame* ``u`` (its outline fits
``[-1, 1]^2``) and placed by ``center`` [2] and ``size`` (world units; a number or ``(width, height)``): a world
point ``x`` maps to ``u = (x - center) / (size / 2)``. A scalar ``size`` is therefore the width of the normalized
frame, e.g. the diameter of a disk; a ``(width, height)`` pair stretches it (a disk becomes an ellipse).

Picture convention (shared by :mod:`mpmtorch.images`, :mod:`mpmtorch.render` and :mod:`mpmtorch.metrics`): an image
or mask is ``[H, W]`` (rows, columns) covering the world rectangle ``extent = (xmin, ymin, xmax, ymax)``; row 0 is
the *top* (largest y), column 0 the left (smallest x). Pixel ``(r, c)`` has its centre at
``x = xmin + (c + 0.5) (xmax - xmin) / W``, ``y = ymax - (r + 0.5) (ymax - ymin) / H``. Grid arrays from the ops are
the other way round (``[res_x, res_y]``, axis 0 = x); never mix the two without a transpose and a flip.

Sampling (:func:`sample_points`, :func:`sample_particles`): a regular square lattice of spacing
``h = dx / sqrt(ppc)``, i.e. ``ppc`` points per grid cell of area ``dx^2``, with points at
``lattice_origin + (i + 1/2) h``; each point may be jittered by a uniform offset of up to ``jitter * h / 2`` per axis
(deterministic under ``seed``); the points inside the shape are kept. Every particle then stands for the area
``vol = dx^2 / ppc`` and carries ``mass = density * vol``.
"""

from __future__ import annotations

import math
from typing import Callable, Optional, Sequence, Union

import numpy as np
import torch

from ..physics.particles import Particles
from .lattice import MAX_LATTICE_POINTS, SAMPLER_CHUNK_POINTS, check_positive, lattice_points  # noqa: F401  (re-exported)

__all__ = [
    "Shape",
    "MaskShape",
    "disk",
    "ring",
    "disk_with_holes",
    "star",
    "heart",
    "rectangle",
    "square",
    "polygon",
    "text",
    "pixel_centers",
    "rasterize",
    "sample_points",
    "sample_particles",
]

Size = Union[float, Sequence[float]]

# Point-in-polygon builds a [points, edges] table; this bounds its element count per chunk (~32 MB of float64).
POLYGON_CHUNK_ELEMENTS = 1 << 22
# The heart outline: the classic parametric curve x = 16 sin^3 t, y = 13 cos t - 5 cos 2t - 2 cos 3t - cos 4t.
HEART_VERTICES = 256
# Text is rasterized at this font size (pixels) before it becomes a mask shape; larger means smoother outlines.
TEXT_RASTER_PX = 160
# TrueType fonts tried (by file name, found by PIL in the system font folders) before PIL's built-in fonts.
TEXT_FONT_CANDIDATES = ("DejaVuSans-Bold.ttf", "DejaVuSans.ttf", "LiberationSans-Bold.ttf", "Arial Bold.ttf",
                        "Arial.ttf")
# Default material of sampled particles: Young's modulus (Pa) and Poisson ratio, a soft elastic body.
DEFAULT_E = 1.0e4
DEFAULT_NU = 0.3


# --------------------------------------------------------------------------------------------------- helpers


def _pair(name: str, value, positive: bool = False) -> tuple[float, float]:
    try:
        if isinstance(value, (int, float)):
            a = b = float(value)
        else:
            a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or a pair of numbers, got {value!r}") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and not (a > 0 and b > 0):
        raise ValueError(f"{name} must be positive, got {value!r}")
    return a, b


def _as_points(points, op: str) -> torch.Tensor:
    """Points [M, 2] as a float64 tensor (on their device), with a clear error for anything else."""
    if not isinstance(points, torch.Tensor):
        points = torch.as_tensor(np.asarray(points, dtype=np.float64))
    if points.dim() != 2 or points.shape[1] != 2:
        raise ValueError(f"{op}: points must have shape [M, 2], got {list(points.shape)}")
    if not (points.dtype.is_floating_point or points.dtype in (torch.int32, torch.int64)):
        raise TypeError(f"{op}: points must be a real-valued tensor, got {points.dtype}")
    return points.detach().to(torch.float64)


# --------------------------------------------------------------------------------------------------- Shape


class Shape:
    """A 2D region: a normalized inside test placed by a centre and a size.

    Args:
        unit_contains: function of normalized points u [M, 2] (float64) returning bool [M].
        center: (x, y) world position of the normalized origin.
        size: world width (and height) of the normalized frame [-1, 1]^2: a number or (width, height).
        unit_bbox: (umin, vmin, umax, vmax), the tight bounds of the region in the normalized frame.
        unit_area: the region's area in the normalized frame, or None if not known in closed form.
        name: a short description, used in messages and ``repr``.
    """

    def __init__(self, unit_contains: Callable[[torch.Tensor], torch.Tensor], center: Sequence[float] = (0.0, 0.0),
                 size: Size = 2.0, unit_bbox: Sequence[float] = (-1.0, -1.0, 1.0, 1.0),
                 unit_area: Optional[float] = None, name: str = "shape"):
        self._unit_contains = unit_contains
        self.center = _pair("center", center)
        self.size = _pair("size", size, positive=True)
        self.unit_bbox = tuple(float(b) for b in unit_bbox)
        self.unit_area = None if unit_area is None else float(unit_area)
        self.name = name

    @property
    def half_size(self) -> tuple[float, float]:
        return self.size[0] / 2.0, self.size[1] / 2.0

    def contains(self, points) -> torch.Tensor:
        """Inside test: points [M, 2] (world units, tensor or array) -> bool [M] tensor on the points' device."""
        p = _as_points(points, f"{self.name}.contains")
        (cx, cy), (hx, hy) = self.center, self.half_size
        u = torch.stack([(p[:, 0] - cx) / hx, (p[:, 1] - cy) / hy], dim=1)
        return self._unit_contains(u)

    @property
    def bbox(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) in world units."""
        (cx, cy), (hx, hy) = self.center, self.half_size
        u0, v0, u1, v1 = self.unit_bbox
        return cx + hx * u0, cy + hy * v0, cx + hx * u1, cy + hy * v1

    @property
    def area(self) -> Optional[float]:
        """Area in world units^2, or None if the shape has no closed form (then count sampled points)."""
        if self.unit_area is None:
            return None
        hx, hy = self.half_size
        return self.unit_area * hx * hy

    def placed(self, center: Sequence[float], size: Size) -> "Shape":
        """The same outline at another centre and size."""
        return Shape(self._unit_contains, center, size, self.unit_bbox, self.unit_area, self.name)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name}, center={self.center}, size={self.size})"


class MaskShape(Shape):
    """A shape given by a boolean mask [H, W] (row 0 = top), fit into a world box with its aspect ratio kept.

    The mask is scaled uniformly by ``s = min(box_w / W, box_h / H)`` (world units per pixel) and centred at
    ``center``; a world point is inside iff it falls in a True pixel. ``crop=True`` first trims all-False border
    rows and columns, so the mask's own content fills the box. This is how images and text become shapes.

    Args:
        mask: bool [H, W] numpy array or tensor, row 0 the top of the picture.
        center: (x, y) world position of the box centre.
        size: world size of the box: a number (square box) or (width, height).
        crop: trim empty borders first.
        name: a short description for messages.
    """

    def __init__(self, mask, center: Sequence[float] = (0.5, 0.5), size: Size = 0.5, crop: bool = True,
                 name: str = "mask"):
        m = mask.detach().cpu().numpy() if isinstance(mask, torch.Tensor) else np.asarray(mask)
        if m.ndim != 2:
            raise ValueError(f"{name}: mask must be a 2D [H, W] array, got shape {list(m.shape)}")
        m = m.astype(bool)
        if not m.any():
            raise ValueError(f"{name}: mask is empty (no True pixel); nothing to make a shape of")
        if crop:
            rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
            m = m[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
        H, W = m.shape
        box_w, box_h = _pair("size", size, positive=True)
        pixel = min(box_w / W, box_h / H)
        self.mask = torch.from_numpy(np.ascontiguousarray(m))  # [H, W] bool
        self.pixel_size = pixel  # world units per pixel
        # The normalized frame is the mask's own rectangle: u in [-1, 1] across its W columns and H rows.
        super().__init__(self._mask_contains, center, (W * pixel, H * pixel), (-1.0, -1.0, 1.0, 1.0),
                         unit_area=4.0 * float(m.sum()) / (H * W), name=name)

    def _mask_contains(self, u: torch.Tensor) -> torch.Tensor:
        H, W = self.mask.shape
        col = torch.floor((u[:, 0] + 1.0) * (W / 2.0))
        row = (H - 1) - torch.floor((u[:, 1] + 1.0) * (H / 2.0))
        ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
        mask = self.mask.to(u.device)
        flat = (row.clamp(0, H - 1) * W + col.clamp(0, W - 1)).to(torch.int64)
        return ok & mask.reshape(-1)[flat]

    def placed(self, center: Sequence[float], size: Size) -> "MaskShape":
        return MaskShape(self.mask, center, size, crop=False, name=self.name)


# --------------------------------------------------------------------------------------------------- built-ins


def _unit_disk(u: torch.Tensor) -> torch.Tensor:
    return (u * u).sum(1) <= 1.0


def disk(center: Sequence[float] = (0.5, 0.5), size: Size = 0.5) -> Shape:
    """A disk of diameter ``size`` (an ellipse for ``size=(w, h)``). Area pi size^2 / 4."""
    return Shape(_unit_disk, center, size, unit_area=math.pi, name="disk")


def ring(center: Sequence[float] = (0.5, 0.5), size: Size = 0.5, inner_ratio: float = 0.5) -> Shape:
    """An annulus of outer diameter ``size`` and inner diameter ``inner_ratio * size``, 0 < inner_ratio < 1."""
    if not 0.0 < inner_ratio < 1.0:
        raise ValueError(f"ring: inner_ratio must be in (0, 1) (inner over outer radius), got {inner_ratio!r}")
    r2 = float(inner_ratio) ** 2

    def inside(u):
        d2 = (u * u).sum(1)
        return (d2 <= 1.0) & (d2 >= r2)

    return Shape(inside, center, size, unit_area=math.pi * (1.0 - r2), name=f"ring(inner_ratio={inner_ratio})")


def disk_with_holes(center: Sequence[float] = (0.5, 0.5), size: Size = 0.5, holes: int = 2,
                    hole_ratio: Optional[float] = None, ring_ratio: Optional[float] = None) -> Shape:
    """A disk of diameter ``size`` with ``holes`` circular holes (genus ``holes``), evenly arranged.

    One hole sits at the centre; k >= 2 holes sit at angles 90 + 360 j / k degrees on a circle of radius
    ``ring_ratio`` (default 0.5) times the disk radius. Hole radius is ``hole_ratio`` times the disk radius; by
    default 60% of the largest radius at which holes neither touch each other nor the rim. ``holes=0`` is a disk.
    """
    k = int(holes)
    if k != holes or k < 0:
        raise ValueError(f"disk_with_holes: holes must be a non-negative integer, got {holes!r}")
    rho = 0.0 if k <= 1 else (0.5 if ring_ratio is None else float(ring_ratio))
    if k >= 2 and not 0.0 < rho < 1.0:
        raise ValueError(f"disk_with_holes: ring_ratio must be in (0, 1), got {ring_ratio!r}")
    # Largest hole radius that keeps every hole inside the disk and apart from its neighbours.
    limit = 1.0 - rho if k <= 1 else min(1.0 - rho, rho * math.sin(math.pi / k))
    r = 0.6 * limit if hole_ratio is None else float(hole_ratio)
    if k > 0 and not 0.0 < r < limit:
        raise ValueError(f"disk_with_holes: hole_ratio {hole_ratio!r} makes holes overlap each other or the rim; "
                         f"with {k} holes at ring_ratio {rho} it must be in (0, {limit:.4g})")
    angles = [math.pi / 2 + 2 * math.pi * j / k for j in range(k)]
    centres = [(rho * math.cos(a), rho * math.sin(a)) for a in angles]

    def inside(u):
        keep = (u * u).sum(1) <= 1.0
        for hx, hy in centres:
            keep &= (u[:, 0] - hx) ** 2 + (u[:, 1] - hy) ** 2 > r * r
        return keep

    return Shape(inside, center, size, unit_area=math.pi * (1.0 - k * r * r), name=f"disk_with_holes({k})")


def _polygon_contains(vertices: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
    """Even-odd rule inside test for a closed polygon with vertices [V, 2] (float64)."""
    a = vertices
    b = torch.roll(vertices, -1, dims=0)

    def inside(u):
        out = torch.zeros(u.shape[0], dtype=torch.bool, device=u.device)
        A, B = a.to(u.device), b.to(u.device)
        step = max(1, POLYGON_CHUNK_ELEMENTS // max(1, A.shape[0]))
        for s in range(0, u.shape[0], step):
            x, y = u[s:s + step, 0:1], u[s:s + step, 1:2]  # [m, 1]
            straddles = (A[:, 1] > y) != (B[:, 1] > y)  # [m, V]
            dy = torch.where(straddles, B[:, 1] - A[:, 1], torch.ones_like(B[:, 1] - A[:, 1]))
            x_cross = A[:, 0] + (y - A[:, 1]) * (B[:, 0] - A[:, 0]) / dy
            out[s:s + step] = ((straddles & (x < x_cross)).sum(1) % 2) == 1
        return out

    return inside


def _shoelace(v: torch.Tensor) -> float:
    w = torch.roll(v, -1, dims=0)
    return abs(float((v[:, 0] * w[:, 1] - w[:, 0] * v[:, 1]).sum())) / 2.0


def polygon(vertices, center: Sequence[float] = (0.5, 0.5), size: Size = 0.5, normalize: bool = True,
            name: str = "polygon") -> Shape:
    """A simple polygon (even-odd rule) from vertices [V, 2] in order (either orientation), V >= 3.

    ``normalize=True`` centres the vertices' bounding box and scales it so its longer side spans the normalized
    frame [-1, 1] (aspect kept): ``size`` is then the longer side in world units. ``normalize=False`` takes the
    vertices as already normalized coordinates.
    """
    v = torch.as_tensor(np.asarray(vertices, dtype=np.float64))
    if v.dim() != 2 or v.shape[1] != 2 or v.shape[0] < 3:
        raise ValueError(f"{name}: vertices must have shape [V, 2] with V >= 3, got {list(v.shape)}")
    if not bool(torch.isfinite(v).all()):
        raise ValueError(f"{name}: vertices must be finite")
    if normalize:
        lo, hi = v.min(0).values, v.max(0).values
        half = float((hi - lo).max()) / 2.0
        if half <= 0.0:
            raise ValueError(f"{name}: vertices are all at one point")
        v = (v - (lo + hi) / 2.0) / half
    lo, hi = v.min(0).values, v.max(0).values
    return Shape(_polygon_contains(v), center, size, (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
                 unit_area=_shoelace(v), name=name)


def star(center: Sequence[float] = (0.5, 0.5), size: Size = 0.5, points: int = 5, inner_ratio: float = 0.45) -> Shape:
    """A star with ``points`` tips on a circle of diameter ``size``, the first tip straight up (+y).

    The inner vertices sit at ``inner_ratio`` times the outer radius, 0 < inner_ratio < 1. Area
    ``points * R * r * sin(pi / points)`` (R, r the outer and inner radii).
    """
    n = int(points)
    if n != points or n < 2:
        raise ValueError(f"star: points must be an integer >= 2, got {points!r}")
    if not 0.0 < inner_ratio < 1.0:
        raise ValueError(f"star: inner_ratio must be in (0, 1) (inner over outer radius), got {inner_ratio!r}")
    k = torch.arange(2 * n, dtype=torch.float64)
    angle = math.pi / 2 + math.pi * k / n
    radius = torch.where(k % 2 == 0, torch.ones_like(k), torch.full_like(k, float(inner_ratio)))
    v = torch.stack([radius * torch.cos(angle), radius * torch.sin(angle)], dim=1)
    return polygon(v, center, size, normalize=False, name=f"star({n})")


def heart(center: Sequence[float] = (0.5, 0.5), size: Size = 0.5) -> Shape:
    """A heart (lobes up, tip down) whose bounding box's longer side is ``size``."""
    t = torch.linspace(0.0, 2.0 * math.pi, HEART_VERTICES + 1, dtype=torch.float64)[:-1]
    x = 16.0 * torch.sin(t) ** 3
    y = 13.0 * torch.cos(t) - 5.0 * torch.cos(2 * t) - 2.0 * torch.cos(3 * t) - torch.cos(4 * t)
    return polygon(torch.stack([x, y], dim=1), center, size, normalize=True, name="heart")


def rectangle(center: Sequence[float] = (0.5, 0.5), size: Size = (0.5, 0.25)) -> Shape:
    """An axis-aligned rectangle of ``size = (width, height)`` (a number gives a square)."""
    return Shape(lambda u: (u.abs() <= 1.0).all(1), center, size, unit_area=4.0, name="rectangle")


def square(center: Sequence[float] = (0.5, 0.5), size: float = 0.5) -> Shape:
    """An axis-aligned square of side ``size``."""
    if not isinstance(size, (int, float)):
        raise ValueError(f"square: size must be one number (the side), got {size!r}; use rectangle for (w, h)")
    s = rectangle(center, size)
    s.name = "square"
    return s


def _load_font(font, px: int):
    from PIL import ImageFont

    if font is not None:
        try:
            return ImageFont.truetype(str(font), px)
        except OSError as e:
            raise ValueError(f"text: cannot load font {str(font)!r} ({e}); pass a TrueType/OpenType file path, "
                             f"or font=None to use a system or built-in font") from None
    for name in TEXT_FONT_CANDIDATES:
        try:
            return ImageFont.truetype(name, px)
        except OSError:
            continue
    try:
        return ImageFont.load_default(size=px)  # scalable built-in font (Pillow >= 10.1 with FreeType)
    except (TypeError, OSError, ImportError, AttributeError):
        pass
    try:
        return ImageFont.load_default()  # tiny bitmap font; the mask is then coarse but still usable
    except (OSError, ImportError, AttributeError) as e:
        raise ValueError(f"text: no font is available (no TrueType font among {TEXT_FONT_CANDIDATES} and PIL's "
                         f"built-in font failed: {e}); pass font='/path/to/font.ttf'") from None


def text(string: str, center: Sequence[float] = (0.5, 0.5), size: Size = (0.8, 0.3), font=None) -> MaskShape:
    """The letters of ``string`` as a shape, fit into a box of ``size`` (aspect kept) centred at ``center``.

    Rendered with PIL's ImageFont at ``TEXT_RASTER_PX`` pixels: ``font`` (a TrueType/OpenType path), else the first
    of ``TEXT_FONT_CANDIDATES`` PIL finds, else PIL's built-in font. Raises ValueError if no font can be loaded or
    the string draws nothing (e.g. only spaces).
    """
    from PIL import Image, ImageDraw

    if not isinstance(string, str) or not string.strip():
        raise ValueError(f"text: string must contain at least one visible character, got {string!r}")
    f = _load_font(font, TEXT_RASTER_PX)
    probe = ImageDraw.Draw(Image.new("L", (1, 1)))
    left, top, right, bottom = probe.textbbox((0, 0), string, font=f)
    margin = 2
    img = Image.new("L", (right - left + 2 * margin, bottom - top + 2 * margin), 0)
    ImageDraw.Draw(img).text((margin - left, margin - top), string, fill=255, font=f)
    mask = np.asarray(img) >= 128
    if not mask.any():
        raise ValueError(f"text: {string!r} rendered no pixels with font {getattr(f, 'path', 'built-in')}")
    return MaskShape(mask, center, size, crop=True, name=f"text({string!r})")


# --------------------------------------------------------------------------------------------------- rasterize


def pixel_centers(extent: Sequence[float], width: int, height: int, dtype=torch.float64) -> torch.Tensor:
    """World positions [H, W, 2] of the pixel centres of a ``width`` x ``height`` picture of ``extent``.

    ``extent = (xmin, ymin, xmax, ymax)``; row 0 is the top (largest y), as in the module docstring.
    """
    xmin, ymin, xmax, ymax = (float(e) for e in extent)
    if not (xmax > xmin and ymax > ymin):
        raise ValueError(f"extent must be (xmin, ymin, xmax, ymax) with xmax > xmin and ymax > ymin, got {extent!r}")
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"width and height must be at least 1 pixel, got {width}x{height}")
    W, H = int(width), int(height)
    xs = xmin + (torch.arange(W, dtype=dtype) + 0.5) * ((xmax - xmin) / W)
    ys = ymax - (torch.arange(H, dtype=dtype) + 0.5) * ((ymax - ymin) / H)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy], dim=-1)


def rasterize(shape: Shape, extent: Sequence[float], width: int, height: int) -> np.ndarray:
    """Boolean mask [H, W] (row 0 = top) of the pixels whose centres are inside ``shape``."""
    c = pixel_centers(extent, width, height)
    return shape.contains(c.reshape(-1, 2)).reshape(c.shape[0], c.shape[1]).cpu().numpy()


# --------------------------------------------------------------------------------------------------- sampling


_check_positive = check_positive  # the name the samplers' callers use


def sample_points(shape: Shape, dx: float, ppc: float = 4, jitter: float = 0.0, seed: int = 0,
                  dtype: torch.dtype = torch.float64, device=None,
                  lattice_origin: Sequence[float] = (0.0, 0.0)) -> torch.Tensor:
    """Lattice points inside ``shape``: positions [M, 2] (world units), ``ppc`` per cell of area dx^2.

    This is the target point cloud of a shape, and the positions :func:`sample_particles` uses. Lattice spacing
    ``h = dx / sqrt(ppc)``; points at ``lattice_origin + (i + 1/2) h``, moved by a uniform offset in
    ``[-jitter h / 2, jitter h / 2]`` per axis (``0 <= jitter <= 1``, drawn from ``torch.Generator`` seeded with
    ``seed``, so the same arguments give the same points). Points are ordered row by row (y, then x). The sampler is
    :func:`mpmtorch.shapes.lattice.lattice_points`, shared with the 3D one.
    """
    op = "sample_points"
    if not isinstance(shape, Shape):
        raise TypeError(f"{op}: shape must be a mpmtorch.shapes.Shape, got {type(shape).__name__}")
    return lattice_points(op, shape.name, shape.contains, shape.bbox, dx, ppc, jitter, seed, dtype, device,
                          _pair("lattice_origin", lattice_origin))


def sample_particles(shape: Shape, dx: float, ppc: float = 4, jitter: float = 0.0, seed: int = 0,
                     density: float = 1.0, E: float = DEFAULT_E, nu: float = DEFAULT_NU, material: int = 0,
                     dtype: torch.dtype = torch.float64, device=None,
                     lattice_origin: Sequence[float] = (0.0, 0.0)) -> Particles:
    """Particles filling ``shape``: positions from :func:`sample_points`, vol = dx^2 / ppc, mass = density * vol.

    Args:
        shape: the region to fill. dx: grid cell size (world units). ppc: particles per cell (any positive number;
        a perfect square gives ``sqrt(ppc)`` per cell side on a grid whose origin is ``lattice_origin``).
        jitter, seed: see :func:`sample_points`. density: mass per unit area. E: Young's modulus (Pa).
        nu: Poisson ratio in (-1, 0.5). material: index into the scene's material list.
        dtype: float32 or float64. device: where the tensors live (default CPU).
    Returns: :class:`mpmtorch.particles.Particles` with N particles, all of one material, at rest (v, F, C unset).
    Raises ValueError if no lattice point falls inside the shape (dx too coarse for it).
    """
    op = "sample_particles"
    density = _check_positive(op, "density", density)
    E = _check_positive(op, "E", E)
    if not isinstance(nu, (int, float)) or not -1.0 < nu < 0.5:
        raise ValueError(f"{op}: nu (Poisson ratio) must be in (-1, 0.5), got {nu!r}")
    if int(material) != material or material < 0:
        raise ValueError(f"{op}: material must be a non-negative integer index, got {material!r}")
    x = sample_points(shape, dx, ppc, jitter, seed, dtype, device, lattice_origin)
    if x.shape[0] == 0:
        raise ValueError(f"{op}: no lattice point of spacing dx/sqrt(ppc) = {dx / math.sqrt(ppc):.4g} falls inside "
                         f"{shape.name} (bbox {tuple(round(b, 6) for b in shape.bbox)}); use a smaller dx, a larger "
                         f"ppc or a larger shape")
    return Particles.uniform(x, density=density, vol_per_particle=dx * dx / ppc, E=E, nu=nu, material=int(material))
