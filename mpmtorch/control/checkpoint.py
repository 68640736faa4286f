"""Checkpoints of a control optimization: controls, solver state and counters, written atomically.

A checkpoint is a ``torch.save`` file loaded with ``weights_only=True`` (no code runs on load). It carries a
fingerprint of the problem (config hash, particle count, horizon, control steps and mode); a checkpoint whose
fingerprint differs from the run that wants it, or that cannot be read, is refused with ``CheckpointError``.

Format versions: 2 stores the controls as the state_dict of a :class:`mpmtorch.control.Control` (any kind, or a
``Controls`` of several); 1 (written before control kinds existed) stored F controls ``{step: U [N, 2, 2]}`` and
loads as the F control of that mode (the fingerprint's ``mode``). Other versions are refused.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from typing import Any

import torch

from .controls import _all_tensors

FORMAT = "mpmtorch-checkpoint"
VERSION = 2
# Version 1 held {step: U} F controls; it is upgraded on load (see _upgrade_v1).
READABLE_VERSIONS = (1, 2)


class CheckpointError(ValueError):
    """A checkpoint is corrupt, not ours, or belongs to another problem."""


def config_fingerprint(config: Any) -> str:
    """A stable hash of a JSON-able config (resume-relevant keys only: the caller drops resume/overwrite)."""
    text = json.dumps(config, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def atomic_torch_save(obj: Any, path: str) -> None:
    """Write ``obj`` to ``path`` so a crash leaves either the old file or the new one, never half of one."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".pt", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def controls_state(controls, mode: str = "add") -> dict:
    """The state_dict of ``controls``: a Control (any object with state_dict()) or, as before control kinds, a dict
    {step: U [N, 2, 2]} of F controls in ``mode``."""
    if hasattr(controls, "state_dict"):
        return controls.state_dict()
    if isinstance(controls, dict) and all(isinstance(v, torch.Tensor) for v in controls.values()):
        return {"kind": "F", "mode": mode, "controls": {int(k): v.detach().cpu() for k, v in controls.items()}}
    raise TypeError(f"save_checkpoint: controls must be a Control or a {{step: tensor}} dict, got "
                    f"{type(controls).__name__}")


def save_checkpoint(path: str, fingerprint: dict, controls, solver_state: dict, extra: dict | None = None) -> None:
    """controls: a Control (its state_dict is stored) or {step: U [N, 2, 2]} F controls; solver_state: the solver's
    state_dict(); fingerprint: see load_checkpoint."""
    state = controls_state(controls, fingerprint.get("mode", "add"))
    atomic_torch_save({"format": FORMAT, "version": VERSION, "fingerprint": fingerprint, "controls": state,
                       "solver": solver_state, "extra": extra or {}}, path)


def _upgrade_v1(data: dict, path: str) -> dict:
    controls = data.get("controls")
    if not isinstance(controls, dict) or not all(isinstance(v, torch.Tensor) for v in controls.values()):
        raise CheckpointError(f"checkpoint {path} (format version 1) has no valid controls")
    mode = data.get("fingerprint", {}).get("mode", "add")
    return {**data, "version": VERSION,
            "controls": {"kind": "F", "mode": mode, "controls": {int(k): v for k, v in controls.items()}}}


def load_checkpoint(path: str, fingerprint: dict) -> dict:
    """Load and verify a checkpoint; raises CheckpointError naming what is wrong. ``data["controls"]`` is a
    control state_dict (version 1 files are upgraded to the F control they held): pass it to the problem's
    ``controls.load_state_dict``."""
    if not os.path.exists(path):
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # any unpickling / zip error means the file is unusable
        raise CheckpointError(f"checkpoint {path} cannot be read ({type(exc).__name__}: {exc}); it is corrupt or not "
                              f"an mpmtorch checkpoint. Delete it (or pass overwrite=true) to start over.") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an mpmtorch checkpoint")
    if data.get("version") not in READABLE_VERSIONS:
        raise CheckpointError(f"checkpoint {path} has format version {data.get('version')}; this mpmtorch reads "
                              f"versions {READABLE_VERSIONS}. Resume it with the mpmtorch that wrote it, or pass "
                              f"overwrite=true to start over")
    found = data.get("fingerprint", {})
    diffs = [k for k in sorted(set(found) | set(fingerprint)) if found.get(k) != fingerprint.get(k)]
    if diffs:
        detail = ", ".join(f"{k}: checkpoint {found.get(k)!r} vs run {fingerprint.get(k)!r}" for k in diffs)
        raise CheckpointError(f"checkpoint {path} belongs to a different problem ({detail}); resume with the same "
                              f"command, or pass overwrite=true to start over")
    if data["version"] == 1:
        data = _upgrade_v1(data, path)
    controls = data.get("controls")
    if not isinstance(controls, dict) or "kind" not in controls:
        raise CheckpointError(f"checkpoint {path} has no valid controls")
    if not all(bool(torch.isfinite(v).all()) for v in _all_tensors(controls) if v.is_floating_point()):
        raise CheckpointError(f"checkpoint {path} holds non-finite controls; refusing to load it")
    return data


def load_controls_into(controls, data: dict, path: str) -> None:
    """Copy a loaded checkpoint's controls into ``controls`` (in place), as CheckpointError if they do not fit."""
    try:
        controls.load_state_dict(data["controls"])
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"checkpoint {path}: its controls do not fit this run ({exc}); resume with the same "
                              f"command, or pass overwrite=true to start over") from None
