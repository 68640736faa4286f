"""The pictures and shape metrics of a 3D run (sim.dim=3), composed from mpmtorch.pictures.render3d: the 3D twin of
:class:`mpmtorch.app.pictures.PictureContext`, with the same methods, so the morph and simulate apps do not care
which they hold.

``logging.render`` picks the views of every frame (animation, TensorBoard images), stacked top to bottom:

- ``mass``: the report's mass rendering carried to 3D: the column density seen along three orthographic views
  (front: along -z, side: along -x, top: along -y), coloured by the 2D rule (white empty, blue, green, red at the
  reference). The reference is the target's own peak column density over the three views, so a body that fills the
  target reads in the target's colours in every frame;
- ``points``: the particles as lit discs (z-buffered, Lambert-shaded with normals from the density gradient), in the
  same three views.

(The F ellipses are 2D only; the config refuses them in 3D.) Every picture frames the whole domain, so ejected mass
stays in view. After a stage the run also writes a turntable GIF of the final state (:meth:`turntable`).

Shape metrics in 3D (:meth:`shape_metrics`), as the 2D ones with voxels for pixels:

- ``iou``: the voxels (``VOXELS_PER_CELL`` per grid cell and axis) whose density, the particles' mass scattered to the
  simulation grid and read back with the same B-spline at the voxel centre, reaches ``MASK_THRESHOLD`` of the rest
  density, against the voxels whose centre is inside the target solid;
- ``ejected_mass_fraction``: the fraction of the mass whose particle lies outside the target solid;
- ``ejected_density``: the mass-weighted mean density (over the rest density) at the ejected particles;
- ``chamfer``: the symmetric Chamfer distance to the target points (mpmtorch.pictures.metrics).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np
import torch

from ..ops import reference
from ..ops.functions import p2g_mass
from ..ops.stencil import margins
from ..physics.grid import Grid
from ..pictures import metrics
from ..pictures import render
from ..pictures import render3d as r3
from ..shapes.solids import Solid

RENDER_KINDS_3D = ("mass", "points")
VIEWS = ("front", "side", "top")
# The metric voxels: this many per grid cell along each axis (dx / 2, as the 2D masks' 4 pixels per cell of a
# 2D grid; a 3D mask at dx / 4 would cost 8x the voxels for little).
VOXELS_PER_CELL = 2
MASK_THRESHOLD = metrics.DEFAULT_MASK_THRESHOLD
TURNTABLE_FRAMES = 16
TARGET_POINT_COLOR = (20, 170, 60)


def check_render_3d(kinds) -> tuple:
    kinds = tuple(str(k) for k in kinds)
    bad = [k for k in kinds if k not in RENDER_KINDS_3D]
    if not kinds or bad:
        raise ValueError(f"logging.render: in 3D each entry must be one of {list(RENDER_KINDS_3D)} (the F ellipses "
                         f"are a 2D picture), got {list(kinds)}")
    return kinds


class PictureContext3D:
    """Renders frames of one 3D grid and target solid: the views of ``render``, result-above-target panels, shape
    metrics, a turntable.

    target_x [M, 3], target_mass [M]: the target's points and their masses at the rest density (they set the colour
    reference of the mass views and are drawn as the target).
    """

    def __init__(self, grid: Grid, target: Solid, render_px: int, order: int = 2, backend: str = "compiled",
                 rest_density: float = 1.0, render_kinds: Sequence[str] = ("mass",),
                 target_x: Optional[torch.Tensor] = None, target_mass: Optional[torch.Tensor] = None):
        if grid.dim != 3:
            raise ValueError(f"PictureContext3D: needs a 3D grid, got a {grid.dim}D one (use PictureContext)")
        if target_x is None or target_mass is None:
            raise ValueError("PictureContext3D: needs the target's points and masses (target_x, target_mass)")
        self.grid, self.target, self.order, self.backend = grid, target, order, backend
        self.rest_density = float(rest_density)
        self.kinds = check_render_3d(render_kinds)
        self.pixels = int(render_px)
        lo = [float(o) for o in grid.origin]
        side = [(r - 1) * grid.dx for r in grid.res]
        self.center = tuple(lo[a] + 0.5 * side[a] for a in range(3))
        self.half_width = 0.5 * max(side)
        self.target_x = target_x.detach().to("cpu", torch.float64)
        self.target_mass = target_mass.detach().to("cpu", torch.float64) * self.rest_density
        self.reference = max(self._peak(self.target_x, self.target_mass), 1e-300)
        self.width = 3 * self.pixels  # of one row of views (before the panel's labels and padding)

    # ------------------------------------------------------------------------------------------------ pictures

    def _frame_kw(self) -> dict:
        return dict(center=self.center, half_width=self.half_width, pixels=self.pixels, order=self.order)

    def _peak(self, x: torch.Tensor, mass: torch.Tensor) -> float:
        kw = self._frame_kw()
        with torch.no_grad():
            return max(float(r3.projected_density(x, mass, v, dx=self.grid.dx, backend=self.backend, **kw).max())
                       for v in VIEWS)

    def row(self, x: torch.Tensor, mass: torch.Tensor, kind: str, label: str = "") -> np.ndarray:
        """One kind's three views side by side, labelled."""
        x = x.detach().to("cpu", torch.float64)
        mass = mass.detach().to("cpu", torch.float64)
        kw = self._frame_kw()
        if kind == "mass":
            pics = [r3.render_density_3d(x, mass, v, dx=self.grid.dx, reference_column_density=self.reference,
                                         backend=self.backend, **kw) for v in VIEWS]
        else:
            normals = r3.point_normals(x, mass, self.grid.dx, self.order) if x.shape[0] else None
            pics = [r3.render_points_3d(x, mass, v, dx=self.grid.dx, normals=normals, **kw) for v in VIEWS]
        labels = [f"{label}{v}" for v in VIEWS]
        return np.asarray(render.panel(pics, labels).convert("RGB"))

    def mass_frame(self, x: torch.Tensor, mass: torch.Tensor) -> np.ndarray:
        """The projected mass rendering of particles x [N, 3] with masses [N], three views: uint8 [H, W, 3]."""
        return self.row(x, mass, "mass")

    def views(self, x: torch.Tensor, mass: torch.Tensor, F: Optional[torch.Tensor] = None) -> list[np.ndarray]:
        """One row of three views per kind of ``render`` (F is not drawn in 3D)."""
        return [self.row(x, mass, k) for k in self.kinds]

    def frame(self, x: torch.Tensor, mass: torch.Tensor, F: Optional[torch.Tensor] = None) -> np.ndarray:
        """An animation frame: the rows of ``render``, top to bottom."""
        return stack_rows(self.views(x, mass, F))

    def target_frame(self) -> np.ndarray:
        """The target points' projected density in the three views (the target's own colours)."""
        return self.row(self.target_x, self.target_mass, "mass", "target ")

    def final_vs_target(self, x: torch.Tensor, mass: torch.Tensor, F: Optional[torch.Tensor] = None) -> np.ndarray:
        """[H, W, 3] uint8: the result's rows above the target's row."""
        rows = [self.row(x, mass, k, "result ") for k in self.kinds]
        return stack_rows(rows + [self.target_frame()])

    def turntable(self, x: torch.Tensor, mass: torch.Tensor, frames: int = TURNTABLE_FRAMES) -> list[np.ndarray]:
        """Lit-point pictures of x [N, 3] from ``frames`` angles around the up axis (elevation 20 degrees)."""
        x = x.detach().to("cpu", torch.float64)
        return r3.turntable_frames(x, mass.detach().to("cpu", torch.float64), dx=self.grid.dx, frames=frames,
                                   kind="points", **self._frame_kw())

    # ------------------------------------------------------------------------------------------------ metrics

    def voxel_centers(self) -> torch.Tensor:
        """Centres [V, 3] of the metric voxels: the domain where a B-spline stencil fits the grid, cut into cubes of
        dx / VOXELS_PER_CELL."""
        lo_m, hi_m = margins(self.order)
        h = self.grid.dx / VOXELS_PER_CELL
        axes = []
        for a in range(3):
            lo = self.grid.origin[a] + lo_m * self.grid.dx
            hi = self.grid.origin[a] + (self.grid.res[a] - hi_m) * self.grid.dx
            n = int(math.floor((hi - lo) / h + 1e-9))
            axes.append(lo + (torch.arange(n, dtype=torch.float64) + 0.5) * h)
        g = torch.meshgrid(*axes, indexing="ij")
        return torch.stack([t.reshape(-1) for t in g], 1)

    def density_at(self, x: torch.Tensor, mass: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """Density [M] (mass per volume) of particles x [N, 3], mass [N] at points [M, 3]: the mass scattered to the
        simulation grid and read back with the same B-spline basis, over dx^3."""
        g = self.grid
        x = x.detach().to(torch.float64)
        with torch.no_grad():
            gm = p2g_mass(x, mass.detach().to(torch.float64), g.origin, g.dx, g.res, self.order,
                          backend=self.backend)
            s = reference._Stencil("PictureContext3D.density_at", points.to(gm.device, torch.float64), g.origin, g.dx,
                                   g.res, self.order)
            return ((s.w * gm.reshape(-1)[s.flat]).sum(1) / g.dx ** 3).cpu()

    def shape_metrics(self, x: torch.Tensor, mass: torch.Tensor, target_x: torch.Tensor) -> dict:
        """iou (voxels), ejected_mass_fraction, ejected_density and chamfer: the module docstring."""
        x, mass = x.detach(), mass.detach()
        lo_m, hi_m = margins(self.order)
        lo = torch.tensor([o + lo_m * self.grid.dx for o in self.grid.origin], dtype=x.dtype, device=x.device)
        hi = torch.tensor([o + (r - hi_m) * self.grid.dx for o, r in zip(self.grid.origin, self.grid.res)],
                          dtype=x.dtype, device=x.device)
        keep = ((x >= lo) & (x < hi)).all(1)  # the simulator keeps bodies there; a file may not
        xk, mk = x[keep], mass[keep]
        voxels = self.voxel_centers()
        rho = self.density_at(xk, mk, voxels) / self.rest_density
        result_mask = (rho >= MASK_THRESHOLD).numpy()
        target_mask = self.target.contains(voxels).cpu().numpy()
        total = float(mass.double().sum())
        outside = ~self.target.contains(x.double()).cpu()
        ejected = float(mass.double().cpu()[outside].sum())
        dens = float("nan")
        if ejected > 0:
            xo = x.double().cpu()[outside & keep.cpu()]
            wo = mass.double().cpu()[outside & keep.cpu()]
            if xo.shape[0]:
                dens = float((self.density_at(xk, mk, xo) / self.rest_density * wo).sum() / wo.sum())
        return {
            "iou": metrics.iou(result_mask, target_mask),
            "ejected_mass_fraction": ejected / total if total > 0 else float("nan"),
            "ejected_density": dens,
            "chamfer": float(metrics.chamfer_distance(x.double().cpu(), target_x.detach().double().cpu())),
        }


def stack_rows(rows: Sequence[np.ndarray]) -> np.ndarray:
    """Pictures uint8 [H_k, W_k, 3] top to bottom, padded on the right with the background to one width."""
    rows = list(rows)
    if len(rows) == 1:
        return rows[0]
    width = max(r.shape[1] for r in rows)
    out = []
    for r in rows:
        if r.shape[1] < width:
            pad = np.empty((r.shape[0], width - r.shape[1], 3), dtype=np.uint8)
            pad[...] = render.BACKGROUND
            r = np.concatenate([r, pad], axis=1)
        out.append(r)
    return np.concatenate(out, axis=0)
