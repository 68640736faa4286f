"""``mpmtorch-simulate``: forward simulation of a scene, with or without saved controls (Hydra app).

    mpmtorch-simulate                                     # a disk relaxing (no controls) for sim.steps steps
    mpmtorch-simulate controls_from=outputs/morph         # replay a morph run's optimized controls
    mpmtorch-simulate set_F=[0.8,0,0.2,0.8]               # report Fig. 2: set F at step 0 and let the body relax
    mpmtorch-simulate sim=small3d scene=box material=snow set_F=[0.9,0,0,0,1,0,0,0,1.1]   # the same in 3D

Outputs in the run directory: initial.npz, final.npz, frames.npz (positions every logging.frames_every steps),
animation.gif and animation_last.png, metrics.json (steps, dt, wall time, mass, momentum).
"""

from __future__ import annotations

import os
import time

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from ..control.controls import FControl
from . import build
from . import pictures
from .config import ConfigError, validate_common
from .entry import hydra_main
from .morph import make_body, make_picture_context
from ..shapes.pointcloud_io import atomic_writer
from .outputs import guard_run_dir, load_controls, save_state, write_json
from .rundir import RunDirLock, commit


def run_simulate(cfg: DictConfig, out_dir: str) -> dict:
    """A forward simulation described by ``cfg`` into ``out_dir`` (owned by this process while it runs; nothing is
    written there before every check has passed). Returns metrics."""
    validate_common(cfg)
    with RunDirLock(out_dir):
        return _run_simulate(cfg, out_dir)


def _run_simulate(cfg: DictConfig, out_dir: str) -> dict:
    guard_run_dir(out_dir, False, cfg.overwrite)
    if cfg.sim.threads:
        torch.set_num_threads(int(cfg.sim.threads))
    torch.manual_seed(int(cfg.seed))
    dtype = build.DTYPES[cfg.sim.dtype]
    grid = build.make_grid(cfg.sim)
    particles = make_body(cfg, grid, dtype).to(build.make_device(cfg.sim.device, cfg.sim.backend))
    steps = int(cfg.sim.steps)
    controls = None
    if cfg.controls_from and cfg.set_F is not None:
        raise ConfigError("config keys 'controls_from' and 'set_F' exclude each other; give one")
    if cfg.controls_from:
        controls = load_controls(os.path.expanduser(cfg.controls_from), dtype=dtype)
        bad = [U for U in controls.parameters() if U.shape[0] != particles.n]
        if bad:
            raise ConfigError(f"controls_from={cfg.controls_from}: its controls are for {bad[0].shape[0]} "
                              f"particles but this scene has {particles.n}; use the morph run's scene settings")
        # Control steps past the horizon never act.
    elif cfg.set_F is not None:
        D = grid.dim
        if len(cfg.set_F) != D * D:
            names = ", ".join(f"F{i}{j}" for i in range(D) for j in range(D))
            raise ConfigError(f"config key 'set_F': needs {D * D} entries [{names}] on a {D}D grid, got "
                              f"{list(cfg.set_F)}")
        U = torch.tensor(list(cfg.set_F), dtype=dtype, device=particles.x.device).reshape(1, D, D)
        U = U.expand(particles.n, D, D).contiguous()
        controls = FControl({0: U}, "set")
    sim = build.make_simulator(cfg.sim, cfg.material, grid, particles)
    # Every check has passed: from here on the run writes.
    commit(out_dir, cfg)
    with open(os.path.join(out_dir, "config_resolved.yaml"), "w") as f:
        f.write(OmegaConf.to_yaml(cfg, resolve=True))
    save_state(os.path.join(out_dir, "initial.npz"), particles, particles.initial_state())
    t0 = time.perf_counter()
    with torch.no_grad():
        r = sim.rollout(particles, steps, controls, record_every=int(cfg.logging.frames_every),
                        checkpoint_every=int(cfg.sim.checkpoint_every))
    wall = time.perf_counter() - t0
    save_state(os.path.join(out_dir, "final.npz"), particles, r.final)
    with atomic_writer(os.path.join(out_dir, "frames.npz")) as f:
        np.savez(f, steps=np.array(r.frame_steps), x=np.stack([x.cpu().numpy() for x in r.frames]))
    region = build.make_shape(cfg.scene.body) if cfg.scene.body.shape != "file" else None
    if region is not None:
        ctx = make_picture_context(cfg, grid, region, particles.x, particles.vol)
        frames = [ctx.mass_frame(x, particles.mass) for x in r.frames]
        pictures.write_animation(os.path.join(out_dir, "animation.gif"), frames, fps=cfg.logging.fps)
    m = particles.mass.detach()
    metrics = {"steps": steps, "dt": sim.dt, "wall_time_s": wall, "ms_per_step": 1e3 * wall / max(steps, 1),
               "n_particles": particles.n, "total_mass": float(m.sum()),
               "momentum": [float(v) for v in (m[:, None] * r.final.v).sum(0)],
               "controls": None if controls is None else controls.describe(), "threads": torch.get_num_threads()}
    write_json(os.path.join(out_dir, "metrics.json"), metrics)
    return metrics


def main() -> None:
    hydra_main("mpmtorch-simulate", "simulate", run_simulate,
               lambda m, out: f"{m['steps']} steps of {m['n_particles']} particles in {m['wall_time_s']:.2f} s; "
                              f"outputs in {out}")


if __name__ == "__main__":
    main()
