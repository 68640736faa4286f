"""The pictures a morph run makes, composed from mpmtorch.render / metrics / animation for one scene."""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np
import torch

from ..pictures import animation
from ..pictures import metrics
from ..pictures import render
from ..physics.grid import Grid
from ..shapes.primitives import Shape, rasterize


class PictureContext:
    """Renders frames of one grid and target: mass renderings, result-beside-target panels and shape metrics."""

    def __init__(self, grid: Grid, target: Shape, render_px: int, order: int = 2, backend: str = "compiled",
                 rest_density: float = 1.0):
        self.grid, self.target, self.order, self.backend = grid, target, order, backend
        self.rest_density = rest_density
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

    def target_frame(self) -> np.ndarray:
        return render.mask_to_rgb(self.target_mask)

    def final_vs_target(self, x: torch.Tensor, mass: torch.Tensor) -> np.ndarray:
        """[H, W', 3] uint8: the result's mass rendering beside the target."""
        pic = render.panel([self.mass_frame(x, mass), self.target_frame()], ["result", "target"])
        return np.asarray(pic.convert("RGB"))

    def shape_metrics(self, x: torch.Tensor, mass: torch.Tensor, target_x: torch.Tensor) -> dict:
        x, mass = x.detach(), mass.detach()
        result_mask = metrics.mass_mask(x, mass, self.grid.origin, self.grid.dx, self.grid.res, self.order,
                                        reference_density=self.rest_density, extent=self.extent,
                                        pixels_per_cell=self.ppc_px, drop_outside=True, backend=self.backend)
        target_mask = rasterize(self.target, self.extent, result_mask.shape[1], result_mask.shape[0])
        return {
            "iou": metrics.iou(result_mask, target_mask),
            "ejected_mass_fraction": metrics.ejected_fraction(x, mass, self.target),
            "chamfer": float(metrics.chamfer_distance(x, target_x.detach().to(x.dtype))),
        }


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


def write_animation(path: str, frames: Sequence[np.ndarray], fps: int) -> None:
    if frames:
        animation.write_gif(path, frames, fps=min(fps, animation.MAX_GIF_FPS))
    # A poster of the last frame for quick viewing (and for galleries).
    if frames:
        render.save_png(frames[-1], os.path.splitext(path)[0] + "_last.png")
