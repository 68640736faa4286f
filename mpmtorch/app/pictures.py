"""The pictures a morph run makes, composed from mpmtorch.render / metrics / animation for one scene.

``logging.render`` picks the views of every frame, several at once side by side (``RENDER_KINDS``):

- ``mass``: the mass rendering (density colours: white empty, blue, green, red at the rest density);
- ``points``: each particle a dot (red), the target points over them (green), as in the report's Fig. 3;
- ``ellipses``: each particle the ellipse its F makes of a circle (red), the target points (green).

The same views go into the animation (GIF, and MP4 where imageio-ffmpeg or moviepy<2 is installed), the
TensorBoard images and the gallery.
"""

from __future__ import annotations

import math
import os
from typing import Optional, Sequence

import numpy as np
import torch

from ..pictures import animation
from ..pictures import metrics
from ..pictures import render
from ..physics.grid import Grid
from ..shapes.primitives import Shape, rasterize

RENDER_KINDS = ("mass", "points", "ellipses")
# The report's Fig. 3 colours: controlled particles red, their target points green.
PARTICLE_COLOR = (220, 30, 30)
TARGET_POINT_COLOR = (20, 170, 60)
TARGET_POINT_ALPHA = 0.55
# Radii as fractions of the particle spacing sqrt(mass / rest density): ellipses touch at rest, dots do not.
ELLIPSE_RADIUS = 0.5
POINT_RADIUS = 0.3
TARGET_POINT_RADIUS = 0.25
# Ejected-mass and edge metrics: densities as fractions of the rest density.
EDGE_BAND = (0.1, 0.9)  # the density band counted as a blurred edge
EDGE_REACH_CELLS = 2.0  # edge pixels counted within this many cells of the target's boundary
# Detached (the report's "ejected") mass: outside the target and farther than this from the body's main piece (the
# pieces of the density mask that overlap the target), one cell being what a particle's kernel reaches.
DETACH_REACH_CELLS = 1.0


def check_render(kinds) -> tuple:
    kinds = tuple(str(k) for k in kinds)
    bad = [k for k in kinds if k not in RENDER_KINDS]
    if not kinds or bad:
        raise ValueError(f"logging.render: each entry must be one of {list(RENDER_KINDS)} (several at once are drawn "
                         f"side by side), got {list(kinds)}")
    return kinds


class PictureContext:
    """Renders frames of one grid and target: the views of ``render``, result-beside-target panels, shape metrics.

    target_x: [M, 2] target points drawn over the points/ellipses views (None: the target mask is drawn instead).
    """

    def __init__(self, grid: Grid, target: Shape, render_px: int, order: int = 2, backend: str = "compiled",
                 rest_density: float = 1.0, render_kinds: Sequence[str] = ("mass",),
                 target_x: Optional[torch.Tensor] = None):
        self.grid, self.target, self.order, self.backend = grid, target, order, backend
        self.rest_density = rest_density
        self.kinds = check_render(render_kinds)
        self.target_x = None if target_x is None else target_x.detach().to(torch.float64).cpu()
        cells = grid.res[0] - 1
        self.ppc_px = max(1, int(round(render_px / cells)))
        self.extent = render.grid_extent(grid.origin, grid.dx, grid.res)
        probe = self.mass_frame(torch.zeros(0, 2, dtype=torch.float64), torch.zeros(0, dtype=torch.float64))
        self.height, self.width = probe.shape[:2]
        self.target_mask = rasterize(target, self.extent, self.width, self.height)

    def mass_frame(self, x: torch.Tensor, mass: torch.Tensor) -> np.ndarray:
        """The mass rendering of particles x [N, 2] with masses [N]: uint8 [H, W, 3], y up."""
        return render.render_mass(x.detach(), mass.detach().to(x.dtype), self.grid.origin, self.grid.dx,
                                  self.grid.res, self.order, reference_density=self.rest_density,
                                  pixels_per_cell=self.ppc_px, extent=self.extent, drop_outside=True,
                                  backend=self.backend)

    def _spacing(self, mass: torch.Tensor) -> float:
        m = float(mass.detach().double().mean()) if mass.numel() else self.grid.dx ** 2 / 4
        return math.sqrt(m / self.rest_density)

    def points_frame(self, x: torch.Tensor, mass: torch.Tensor, F: Optional[torch.Tensor] = None) -> np.ndarray:
        """Particles as dots (F None) or as their F ellipses (F [N, 2, 2]), red, the target points green over them:
        uint8 [H, W, 3] of the mass frame's size and extent."""
        h = self._spacing(mass)
        kw = dict(extent=self.extent, width=self.width, color=PARTICLE_COLOR, target_color=TARGET_POINT_COLOR,
                  target_alpha=TARGET_POINT_ALPHA)
        if self.target_x is not None:
            kw.update(target_points=self.target_x, target_radius=TARGET_POINT_RADIUS * h)
        else:
            kw["target_mask"] = self.target_mask
        img = render.render_points(x.detach().double().cpu(), None if F is None else F.detach().double().cpu(),
                                   radius=(ELLIPSE_RADIUS if F is not None else POINT_RADIUS) * h, **kw)
        a = render.as_rgb_array(img)
        if a.shape[:2] != (self.height, self.width):
            from PIL import Image

            a = np.asarray(Image.fromarray(a).resize((self.width, self.height), Image.NEAREST))
        return a

    def views(self, x: torch.Tensor, mass: torch.Tensor, F: Optional[torch.Tensor] = None) -> list[np.ndarray]:
        """One picture per kind of ``render``; the ellipses view needs F [N, 2, 2] (identity if None)."""
        out = []
        for k in self.kinds:
            if k == "mass":
                out.append(self.mass_frame(x, mass))
            elif k == "points":
                out.append(self.points_frame(x, mass))
            else:
                Fe = F if F is not None else torch.eye(2, dtype=torch.float64).expand(x.shape[0], 2, 2)
                out.append(self.points_frame(x, mass, Fe))
        return out

    def frame(self, x: torch.Tensor, mass: torch.Tensor, F: Optional[torch.Tensor] = None) -> np.ndarray:
        """An animation frame: the views of ``render`` side by side (labelled when there are several)."""
        pics = self.views(x, mass, F)
        if len(pics) == 1:
            return pics[0]
        return np.asarray(render.panel(pics, list(self.kinds)).convert("RGB"))

    def target_frame(self) -> np.ndarray:
        return render.mask_to_rgb(self.target_mask)

    def final_vs_target(self, x: torch.Tensor, mass: torch.Tensor, F: Optional[torch.Tensor] = None) -> np.ndarray:
        """[H, W', 3] uint8: the result's views beside the target."""
        pics = self.views(x, mass, F)
        labels = ["result"] if len(pics) == 1 else [f"result ({k})" for k in self.kinds]
        pic = render.panel(pics + [self.target_frame()], labels + ["target"])
        return np.asarray(pic.convert("RGB"))

    def shape_metrics(self, x: torch.Tensor, mass: torch.Tensor, target_x: torch.Tensor) -> dict:
        """iou, ejected_mass_fraction (all the mass outside the target: a body not yet in shape counts), chamfer,
        and the report's Fig. 5 observations: ``ejected_density`` (the mass-weighted mean density, over the rest
        density, at the particles outside the target: low when that mass is spread thin), ``detached_mass_fraction``
        and ``detached_density`` (the same for the mass the report calls ejected: outside the target and cut off from
        the body's main piece, see :meth:`ejection_and_edge`) and ``edge_width_cells`` (the area near the target's
        boundary whose density is inside ``EDGE_BAND`` of the rest density, over the boundary's length, in cells:
        small for a sharp outline)."""
        x, mass = x.detach(), mass.detach()
        rho = render.density_field(x, mass.to(x.dtype), self.grid.origin, self.grid.dx, self.grid.res, self.order,
                                   pixels_per_cell=metrics.DEFAULT_MASK_PIXELS_PER_CELL, extent=self.extent,
                                   drop_outside=True, backend=self.backend)
        f = (rho / self.rest_density).cpu().numpy()
        result_mask = f >= metrics.DEFAULT_MASK_THRESHOLD
        target_mask = rasterize(self.target, self.extent, result_mask.shape[1], result_mask.shape[0])
        out = {
            "iou": metrics.iou(result_mask, target_mask),
            "ejected_mass_fraction": metrics.ejected_fraction(x, mass, self.target),
            "chamfer": float(metrics.chamfer_distance(x, target_x.detach().to(x.dtype))),
        }
        out.update(self.ejection_and_edge(x, mass, f, target_mask))
        return out

    def ejection_and_edge(self, x, mass, f: np.ndarray, target_mask: np.ndarray) -> dict:
        """Densities at the mass outside the target, detached mass and edge width (see :meth:`shape_metrics`).

        Detached: a particle outside the target whose pixel is farther than ``DETACH_REACH_CELLS`` from the body's
        main piece, the 8-connected pieces of the mask (density >= the IoU threshold) that overlap the target. Mass
        outside the target but still joined to the body (a body not yet in shape, the blurred band along its edge)
        is not detached; a droplet flung off, or mass spread too thin to reach the mask, is."""
        inside = self.target.contains(x).cpu()
        outside = ~inside
        xmin, ymin, xmax, ymax = self.extent
        H, W = f.shape
        xp = x.double().cpu().numpy()
        col = np.clip(((xp[:, 0] - xmin) / (xmax - xmin) * W).astype(np.int64), 0, W - 1)
        row = np.clip(((ymax - xp[:, 1]) / (ymax - ymin) * H).astype(np.int64), 0, H - 1)
        w_all = mass.double().cpu().numpy()
        # Density at each particle: the pixel of the density field it falls in.
        f_at = f[row, col]

        def mean_density(sel: np.ndarray) -> float:
            w = w_all[sel]
            return float((f_at[sel] * w).sum() / w.sum()) if w.sum() > 0 else float("nan")

        out_np = outside.numpy()
        dens = mean_density(out_np)
        pix = (self.extent[2] - self.extent[0]) / f.shape[1]
        tm = np.asarray(target_mask, dtype=bool)
        detached_frac = detached_dens = float("nan")
        try:
            from scipy.ndimage import binary_dilation, label

            pieces, _ = label(f >= metrics.DEFAULT_MASK_THRESHOLD, structure=np.ones((3, 3), dtype=bool))
            main = np.unique(pieces[tm & (pieces > 0)])
            body = np.isin(pieces, main[main > 0])
            reach = int(math.ceil(DETACH_REACH_CELLS * self.grid.dx / pix))
            yy, xx = np.mgrid[-reach:reach + 1, -reach:reach + 1]
            body = binary_dilation(body, structure=(yy * yy + xx * xx) <= reach * reach)
            detached = out_np & ~body[row, col]
            detached_frac = float(w_all[detached].sum() / w_all.sum())
            detached_dens = mean_density(detached)
        except ImportError:  # without scipy: not measured
            pass
        edges = np.count_nonzero(tm[1:, :] != tm[:-1, :]) + np.count_nonzero(tm[:, 1:] != tm[:, :-1])
        perimeter = edges * pix * math.pi / 4  # pixel-edge count overestimates a smooth curve's length by 4/pi
        try:
            from scipy.ndimage import distance_transform_edt

            dist = np.minimum(distance_transform_edt(tm), distance_transform_edt(~tm)) * pix
        except ImportError:  # without scipy: the whole picture counts
            dist = np.zeros(tm.shape)
        near = dist <= EDGE_REACH_CELLS * self.grid.dx
        band = near & (f >= EDGE_BAND[0]) & (f < EDGE_BAND[1])
        width = float(np.count_nonzero(band) * pix * pix / perimeter / self.grid.dx) if perimeter > 0 else float("nan")
        return {"ejected_density": dens, "detached_mass_fraction": detached_frac, "detached_density": detached_dens,
                "edge_width_cells": width}


class FrameRecorder:
    """An ``on_step`` callback of Simulator.rollout keeping (x, F) every ``every`` steps and at the last step."""

    def __init__(self, every: int, end_step: int, state):
        self.every, self.end = int(every), int(end_step)
        self.frames = [(state.x.detach().clone(), state.F.detach().clone())]

    def __call__(self, step: int, state) -> None:
        if step % self.every == 0 or step == self.end:
            self.frames.append((state.x.detach().clone(), state.F.detach().clone()))


def write_color_pictures(out_dir: str, stage: int, ctx: PictureContext, particles, final_x: torch.Tensor) -> None:
    """colors_stage<k>.png: the colour renderings of the particles as they start and as they end, side by side."""
    def frame(x):
        return render.render_colors(x.detach(), particles.mass, particles.color, ctx.grid.origin, ctx.grid.dx,
                                    ctx.grid.res, ctx.order, reference_density=ctx.rest_density,
                                    pixels_per_cell=ctx.ppc_px, extent=ctx.extent, drop_outside=True,
                                    backend=ctx.backend)

    pic = render.panel([frame(particles.x), frame(final_x)], ["start", "end"])
    render.save_png(pic, os.path.join(out_dir, f"colors_stage{stage}.png"))


def stack_frames(frames: Sequence[np.ndarray]) -> np.ndarray:
    """[T, H, W, 3] uint8 (empty [0, 1, 1, 3] if there are no frames)."""
    if not frames:
        return np.zeros((0, 1, 1, 3), dtype=np.uint8)
    return np.stack(frames)


def write_animation(path: str, frames: Sequence[np.ndarray], fps: int, mp4: bool = True) -> None:
    """``path`` (a GIF), a poster of the last frame (``<stem>_last.png``) and, where imageio-ffmpeg or moviepy<2 is
    installed and ``mp4``, ``<stem>.mp4``."""
    if not frames:
        return
    animation.write_gif(path, frames, fps=min(fps, animation.MAX_GIF_FPS))
    stem = os.path.splitext(path)[0]
    if mp4 and animation.mp4_available():
        animation.write_mp4(stem + ".mp4", frames, fps=fps)
    render.save_png(frames[-1], stem + "_last.png")
