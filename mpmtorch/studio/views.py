"""Pictures the studio shows, made with mpmtorch.pictures.render: the set-up preview (initial body with the target
outline over it) and the frames of a run, replayed from its directory in one of three renderings.

Rendering modes: "mass" (the report's mass rendering: white, blue < 0.3, green < 0.8, red >= 0.8 of the rest
density), "points" (one dot per particle), "ellipses" (each particle as the ellipse its F makes of a circle).
"""

from __future__ import annotations

import base64
import bisect
import io
import os
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
from omegaconf import OmegaConf

from ..app import build
from ..app.outputs import cast_floating, load_controls
from ..control.controls import Control
from ..physics.particles import State
from ..pictures import render
from ..shapes.pointcloud_io import load_particles
from ..shapes.primitives import rasterize

MODES = ("mass", "points", "ellipses")
# Display size of a picture (pixels per side of the unit square) and the target outline's colour and width.
VIEW_PX = 320
OUTLINE_COLOR = (0, 0, 0)
OUTLINE_PX = 2
# A replay records a frame every `frames_every` steps (the CLI's logging.frames_every), at most this many frames.
MAX_FRAMES = 400


def png_bytes(rgb: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    return buf.getvalue()


def data_url(rgb: np.ndarray) -> str:
    return "data:image/png;base64," + base64.b64encode(png_bytes(rgb)).decode("ascii")


def outline(mask: np.ndarray, width: int = OUTLINE_PX) -> np.ndarray:
    """Boundary pixels of a boolean mask [H, W]: inside pixels within ``width`` of an outside one."""
    m = mask.astype(bool)
    edge = np.zeros_like(m)
    pad = np.pad(m, width, mode="constant", constant_values=False)
    H, W = m.shape
    for dy in range(-width, width + 1):
        for dx in range(-width, width + 1):
            edge |= ~pad[width + dy:width + dy + H, width + dx:width + dx + W]
    return m & edge


@dataclass
class Scene:
    """What a config pictures: its grid, initial particles, target shape and rest density."""

    grid: object
    particles: object
    region: object
    density: float
    order: int

    @property
    def extent(self):
        return render.grid_extent(self.grid.origin, self.grid.dx, self.grid.res)

    def target_mask(self, width: int, height: int) -> np.ndarray:
        return rasterize(self.region, self.extent, width, height)


def scene_of(cfg, particles=None) -> Scene:
    """The Scene of a composed (or resolved) morph config; ``particles`` default to the config's own body."""
    dtype = build.DTYPES[cfg.sim.dtype]
    grid = build.make_grid(cfg.sim)
    if particles is None:
        particles = build.make_particles(cfg.scene, cfg.material, grid, dtype, int(cfg.seed))
    region = build.target_region(cfg.target)
    return Scene(grid, particles, region, float(cfg.scene.density), int(cfg.sim.order))


def picture(scene: Scene, x: torch.Tensor, F: Optional[torch.Tensor], mode: str = "mass", overlay: bool = True,
            px: int = VIEW_PX) -> np.ndarray:
    """One picture uint8 [px, px, 3] of positions x [N, 2] (and F [N, 2, 2] for "ellipses") over the grid."""
    if mode not in MODES:
        raise ValueError(f"picture: mode must be one of {MODES}, got {mode!r}")
    g = scene.grid
    cells = g.res[0] - 1
    if mode == "mass":
        ppc = max(1, int(round(px / cells)))
        rgb = render.render_mass(x.detach(), scene.particles.mass.detach().to(x.dtype), g.origin, g.dx, g.res,
                                 scene.order, reference_density=scene.density, pixels_per_cell=ppc,
                                 extent=scene.extent, drop_outside=True)
        from PIL import Image

        rgb = np.asarray(Image.fromarray(rgb).resize((px, px), Image.NEAREST))
        if overlay:
            rgb = rgb.copy()
            rgb[outline(scene.target_mask(px, px))] = OUTLINE_COLOR
        return rgb
    img = render.render_points(x.detach(), F.detach() if (mode == "ellipses" and F is not None) else None,
                               extent=scene.extent, width=px, radius=0.12 * g.dx if mode == "points" else 0.2 * g.dx)
    rgb = np.asarray(img.convert("RGB"))
    if overlay:
        # The outline, not render_points' filled overlay: a fill tints every ellipse and hides their shapes.
        rgb = rgb.copy()
        rgb[outline(scene.target_mask(rgb.shape[1], rgb.shape[0]))] = render.TARGET_COLOR
    return rgb


def preview(cfg, mode: str = "mass") -> np.ndarray:
    """The set-up preview: the initial body with the target outline over it."""
    scene = scene_of(cfg)
    return picture(scene, scene.particles.x, None, mode, overlay=True)


# ------------------------------------------------------------------------------------------------ run replay


def latest_controls(directory: str, dtype: torch.dtype) -> Optional[tuple[str, Control]]:
    """(source file, controls) of a run: controls.pt once finished, else the newest stage-1 checkpoint. Any control
    kind the library knows replays (F, material, ...): both files hold the controls' state_dict."""
    for name in ("controls.pt", "checkpoint_stage1.pt"):
        path = os.path.join(directory, name)
        if not os.path.isfile(path):
            continue
        try:
            if name == "controls.pt":
                return name, load_controls(path, dtype)
            data = torch.load(path, map_location="cpu", weights_only=True)
        except Exception:  # being replaced at this instant: the other file, or the next poll
            continue
        state = data.get("controls") if isinstance(data, dict) else None
        if not isinstance(state, dict) or "kind" not in state:
            raise ValueError(f"{path}: no controls the studio can replay (not an mpmtorch checkpoint of this version)")
        return name, Control.from_state_dict(cast_floating(state, dtype))
    return None


@dataclass
class Replay:
    """The frames of one run: positions and F every ``frames_every`` steps of the controls' forward rollout, the
    rollout's last state (x, v, C, F, plastic), its time step ``dt`` (s) and the run's animation rate."""

    scene: Scene
    steps: list
    x: list
    F: list
    source: str
    dt: float = 0.0
    final: Optional[State] = None
    fps: float = 10.0  # the run's logging.fps: what its animations play at

    def __len__(self) -> int:
        return len(self.x)

    @property
    def duration(self) -> float:
        """Simulated seconds of the replay: its last recorded step times dt."""
        return self.steps[-1] * self.dt

    def index_at(self, t: float) -> int:
        """The frame showing simulated time ``t`` (s): the last one recorded at or before it, clamped to the run."""
        if not self.dt > 0:
            return 0
        step = float(t) / self.dt + 1e-6  # a frame recorded exactly at t counts as at or before it
        return max(0, bisect.bisect_right(self.steps, step) - 1)

    def frame(self, i: int, mode: str = "mass", overlay: bool = True, px: int = VIEW_PX) -> np.ndarray:
        i = max(0, min(int(i), len(self.x) - 1))
        return picture(self.scene, self.x[i], self.F[i], mode, overlay, px)


def replay(directory: str) -> Replay:
    """Replay a run directory's (current or final) controls forward with the same simulator the CLI built.

    Chained runs (chain > 1) replay their first stage. Raises FileNotFoundError if the directory holds no run."""
    cfg_path = os.path.join(directory, "config_resolved.yaml")
    if not os.path.isfile(cfg_path):
        raise FileNotFoundError(f"{directory} holds no config_resolved.yaml: not a morph run directory")
    cfg = OmegaConf.load(cfg_path)
    dtype = build.DTYPES[cfg.sim.dtype]
    init = os.path.join(directory, "initial.npz")
    particles = load_particles(init).particles if os.path.isfile(init) else None
    if particles is not None:
        particles.x, particles.mass, particles.vol = particles.x.to(dtype), particles.mass.to(dtype), particles.vol.to(dtype)
        particles.E, particles.nu = particles.E.to(dtype), particles.nu.to(dtype)
        for k in ("v", "F", "C"):
            t = getattr(particles, k)
            if t is not None:
                setattr(particles, k, t.to(dtype))
    scene = scene_of(cfg, particles)
    found = latest_controls(directory, dtype)
    controls = found[1] if found else None
    sim = build.make_simulator(cfg.sim, cfg.material, scene.grid, scene.particles)
    steps = int(cfg.sim.steps)
    every = max(int(cfg.logging.frames_every), -(-steps // MAX_FRAMES))
    state0 = sim.initial_state(scene.particles)
    rec_steps, xs, Fs = [0], [state0.x.detach().clone()], [state0.F.detach().clone()]

    def on_step(t, state):
        if t % every == 0 or t == steps:
            rec_steps.append(t)
            xs.append(state.x.detach().clone())
            Fs.append(state.F.detach().clone())

    with torch.no_grad():
        r = sim.rollout(scene.particles, steps, controls, on_step=on_step)
    return Replay(scene, rec_steps, xs, Fs, found[0] if found else "no controls yet (the initial state)",
                  float(sim.dt), r.final.detach(), float(cfg.logging.fps))
