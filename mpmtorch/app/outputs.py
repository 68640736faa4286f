"""Files a run leaves in its directory: run-directory guard, JSON metrics, point clouds, controls."""

from __future__ import annotations

import json
import math
import os
import tempfile
from typing import Any

import torch

from ..control.checkpoint import atomic_torch_save
from ..physics.particles import Particles, State
from ..shapes.pointcloud_io import save_particles

# Files that mark a directory as holding a run (checkpoint_stage<k>.pt are matched by prefix).
MARKER_FILES = ("metrics.json",)


class RunDirectoryError(ValueError):
    """The run directory already holds a run and neither resume nor overwrite was asked for."""


def guard_run_dir(out_dir: str, resume: bool, overwrite: bool) -> None:
    """Refuse to silently overwrite an earlier run's results."""
    taken = [f for f in os.listdir(out_dir) if f in MARKER_FILES or f.startswith("checkpoint_stage")] \
        if os.path.isdir(out_dir) else []
    if taken and not resume and not overwrite:
        raise RunDirectoryError(
            f"run directory {out_dir} already holds a run ({', '.join(sorted(taken))}). Pass resume=true to continue "
            f"it, overwrite=true to replace it, or choose another run_name=...")


def write_json(path: str, data: Any) -> None:
    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v

    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".json", dir=directory)
    with os.fdopen(fd, "w") as f:
        json.dump(clean(data), f, indent=2, sort_keys=True)
    os.replace(tmp, path)


def save_state(path: str, particles: Particles, state: State) -> None:
    """A particle file (npz, see mpmtorch.pointcloud_io) of ``particles`` moved to ``state``."""
    save_particles(path, particles.with_state(state.detach()), Jp=None if state.Jp is None else state.Jp.detach())


def save_controls(path: str, controls, mode: str) -> None:
    atomic_torch_save({"mode": mode, "controls": {int(k): v.detach().cpu() for k, v in controls.controls.items()}},
                      path)


def load_controls(path: str) -> tuple[str, dict]:
    """(mode, {step: U}) from a controls.pt or a run directory holding one."""
    if os.path.isdir(path):
        path = os.path.join(path, "controls.pt")
    if not os.path.exists(path):
        raise FileNotFoundError(f"no controls file at {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"controls file {path} cannot be read ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict) or "controls" not in data or "mode" not in data:
        raise ValueError(f"{path} is not an mpmtorch controls file")
    return data["mode"], {int(k): v for k, v in data["controls"].items()}
