"""Files a run leaves in its directory: run-directory guard, JSON metrics, point clouds, controls."""

from __future__ import annotations

import json
import math
import os
import tempfile
from typing import Any, Optional

import torch

from ..control.checkpoint import atomic_torch_save
from ..control.controls import Controls, FControl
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


CONTROLS_FORMAT = "mpmtorch-controls"
CONTROLS_VERSION = 2


def save_controls(path: str, controls, mode: Optional[str] = None) -> None:
    """Write ``controls`` (any Control, or several in a Controls) as their state_dict. ``mode`` is ignored (the F
    control carries its own); it stays for callers of the version-1 signature."""
    atomic_torch_save({"format": CONTROLS_FORMAT, "version": CONTROLS_VERSION,
                       "controls": Controls.of(controls).state_dict()}, path)


def _cast(obj, dtype):
    if isinstance(obj, torch.Tensor):
        return obj.to(dtype) if obj.is_floating_point() else obj
    if isinstance(obj, dict):
        return {k: _cast(v, dtype) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_cast(v, dtype) for v in obj)
    return obj


def load_controls(path: str, dtype: Optional[torch.dtype] = None) -> Controls:
    """The controls of a controls.pt, or of a run directory holding one (floating tensors cast to ``dtype`` if
    given). Files written before control kinds (``{"mode", "controls": {step: U}}``) load as one F control."""
    if os.path.isdir(path):
        path = os.path.join(path, "controls.pt")
    if not os.path.exists(path):
        raise FileNotFoundError(f"no controls file at {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"controls file {path} cannot be read ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict) or "controls" not in data:
        raise ValueError(f"{path} is not an mpmtorch controls file")
    if dtype is not None:
        data = _cast(data, dtype)
    if data.get("format") != CONTROLS_FORMAT:
        if "mode" not in data:
            raise ValueError(f"{path} is not an mpmtorch controls file")
        return Controls([FControl({int(k): v for k, v in data["controls"].items()}, data["mode"])])
    if data.get("version") != CONTROLS_VERSION:
        raise ValueError(f"controls file {path} has format version {data.get('version')}; this mpmtorch reads "
                         f"version {CONTROLS_VERSION} and the unversioned F-control files before it")
    try:
        return Controls.from_state_dict(data["controls"])
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"controls file {path} cannot be rebuilt: {exc}") from None
