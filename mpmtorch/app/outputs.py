"""Files a run leaves in its directory: run-directory guard, JSON metrics, point clouds, controls."""

from __future__ import annotations

import json
import math
import os
from typing import Any, Optional

import torch

from ..control.checkpoint import (CHECKSUM_KEY, atomic_torch_save, content_digest, read_error,
                                  validate_control_state)
from ..control.controls import CONTROL_MODES, Controls
from ..physics.particles import Particles, State
from ..shapes.pointcloud_io import atomic_writer, save_particles

# Files that mark a directory as holding a run (checkpoint_stage<k>.pt are matched by prefix).
MARKER_FILES = ("metrics.json",)


class RunDirectoryError(ValueError):
    """The run directory already holds a run and neither resume nor overwrite was asked for."""


def _checkpoints(out_dir: str) -> list[str]:
    return sorted(f for f in os.listdir(out_dir) if f.startswith("checkpoint_stage") and f.endswith(".pt")) \
        if os.path.isdir(out_dir) else []


def guard_run_dir(out_dir: str, resume: bool, overwrite: bool) -> None:
    """Refuse to silently overwrite an earlier run's results, and to resume a directory with nothing to resume."""
    taken = [f for f in os.listdir(out_dir) if f in MARKER_FILES or f.startswith("checkpoint_stage")] \
        if os.path.isdir(out_dir) else []
    if taken and not resume and not overwrite:
        raise RunDirectoryError(
            f"run directory {out_dir} already holds a run ({', '.join(sorted(taken))}). Pass resume=true to continue "
            f"it, overwrite=true to replace it, or choose another run_name=...")
    if resume and not _checkpoints(out_dir):
        what = f"it holds {', '.join(sorted(taken))} but no checkpoint_stage<k>.pt" if taken else \
            "it holds no run"
        raise RunDirectoryError(
            f"resume=true: run directory {out_dir} has nothing to resume ({what}: only an mpmtorch-morph run writes "
            f"checkpoints). Drop resume=true to start a run there" + (" with overwrite=true" if taken else "")
            + ", or choose another run_name=...")


def write_json(path: str, data: Any) -> None:
    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v

    # The temporary file is .<name>.*.tmp next to path, renamed over it (never half a file); it follows the umask.
    with atomic_writer(path, "w") as f:
        json.dump(clean(data), f, indent=2, sort_keys=True)


def save_state(path: str, particles: Particles, state: State) -> None:
    """A particle file (npz, see mpmtorch.pointcloud_io) of ``particles`` moved to ``state``."""
    save_particles(path, particles.with_state(state.detach()), Jp=None if state.Jp is None else state.Jp.detach())


CONTROLS_FORMAT = "mpmtorch-controls"
CONTROLS_VERSION = 3
# Version 2 carried no checksum; it is still read.
READABLE_CONTROLS_VERSIONS = (2, 3)


def save_controls(path: str, controls, mode: Optional[str] = None) -> None:
    """Write ``controls`` (any Control, or several in a Controls) as their state_dict. ``mode`` is ignored (the F
    control carries its own); it stays for callers of the version-1 signature."""
    data = {"format": CONTROLS_FORMAT, "version": CONTROLS_VERSION, "controls": Controls.of(controls).state_dict()}
    data[CHECKSUM_KEY] = content_digest(data)
    atomic_torch_save(data, path)


def cast_floating(obj, dtype):
    """``obj`` (tensors, dicts, lists of them) with every floating tensor cast to ``dtype``."""
    if isinstance(obj, torch.Tensor):
        return obj.to(dtype) if obj.is_floating_point() else obj
    if isinstance(obj, dict):
        return {k: cast_floating(v, dtype) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(cast_floating(v, dtype) for v in obj)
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
        raise ValueError(f"controls file {path} cannot be read ({read_error(exc)})") from None
    if not isinstance(data, dict) or "controls" not in data:
        raise ValueError(f"{path} is not an mpmtorch controls file")
    if data.get("format") != CONTROLS_FORMAT:
        if "mode" not in data:
            raise ValueError(f"{path} is not an mpmtorch controls file")
        # The unversioned F-control file: {"mode", "controls": {step: U}}.
        if data["mode"] not in CONTROL_MODES:
            raise ValueError(f"controls file {path}: field 'mode' must be one of {list(CONTROL_MODES)}, got "
                             f"{data['mode']!r}")
        data = {"format": CONTROLS_FORMAT, "version": CONTROLS_VERSION,
                "controls": {"kind": "F", "mode": data["mode"], "controls": data["controls"]}}
    elif not isinstance(data.get("version"), int) or data.get("version") not in READABLE_CONTROLS_VERSIONS:
        raise ValueError(f"controls file {path} has format version {data.get('version')!r}; this mpmtorch reads "
                         f"versions {READABLE_CONTROLS_VERSIONS} and the unversioned F-control files before them")
    elif CHECKSUM_KEY in data or data["version"] >= 3:
        try:
            actual = content_digest(data)
        except TypeError as exc:
            raise ValueError(f"controls file {path}: {exc}; it is corrupt") from None
        if data.get(CHECKSUM_KEY) != actual:
            raise ValueError(f"controls file {path}: its content does not match its checksum (sha256): the file is "
                             f"corrupt")
    try:
        validate_control_state(data["controls"])
    except ValueError as exc:
        raise ValueError(f"controls file {path}: {exc}") from None
    if dtype is not None:
        data = cast_floating(data, dtype)
    try:
        return Controls.from_state_dict(data["controls"])
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"controls file {path} cannot be rebuilt: {exc}") from None
