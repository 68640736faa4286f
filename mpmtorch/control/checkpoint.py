"""Checkpoints of a control optimization: controls, solver state and counters, written atomically.

A checkpoint is a ``torch.save`` file loaded with ``weights_only=True`` (no code runs on load). It carries a
fingerprint of the problem (config hash, particle count, horizon, control steps and mode); a checkpoint whose
fingerprint differs from the run that wants it, or that cannot be read, is refused with ``CheckpointError``.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from typing import Any

import torch

FORMAT = "mpmtorch-checkpoint"
VERSION = 1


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


def save_checkpoint(path: str, fingerprint: dict, controls: dict, solver_state: dict, extra: dict | None = None) -> None:
    """controls: {step: U [N, 2, 2]}; solver_state: the solver's state_dict(); fingerprint: see load_checkpoint."""
    atomic_torch_save({"format": FORMAT, "version": VERSION, "fingerprint": fingerprint,
                       "controls": {int(k): v.detach().cpu() for k, v in controls.items()},
                       "solver": solver_state, "extra": extra or {}}, path)


def load_checkpoint(path: str, fingerprint: dict) -> dict:
    """Load and verify a checkpoint; raises CheckpointError naming what is wrong."""
    if not os.path.exists(path):
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # any unpickling / zip error means the file is unusable
        raise CheckpointError(f"checkpoint {path} cannot be read ({type(exc).__name__}: {exc}); it is corrupt or not "
                              f"an mpmtorch checkpoint. Delete it (or pass overwrite=true) to start over.") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an mpmtorch checkpoint")
    if data.get("version") != VERSION:
        raise CheckpointError(f"checkpoint {path} has format version {data.get('version')}, expected {VERSION}")
    found = data.get("fingerprint", {})
    diffs = [k for k in sorted(set(found) | set(fingerprint)) if found.get(k) != fingerprint.get(k)]
    if diffs:
        detail = ", ".join(f"{k}: checkpoint {found.get(k)!r} vs run {fingerprint.get(k)!r}" for k in diffs)
        raise CheckpointError(f"checkpoint {path} belongs to a different problem ({detail}); resume with the same "
                              f"command, or pass overwrite=true to start over")
    controls = data.get("controls")
    if not isinstance(controls, dict) or not all(isinstance(v, torch.Tensor) for v in controls.values()):
        raise CheckpointError(f"checkpoint {path} has no valid controls")
    if not all(bool(torch.isfinite(v).all()) for v in controls.values()):
        raise CheckpointError(f"checkpoint {path} holds non-finite controls; refusing to load it")
    return data
