"""Server side of the studio's Morph tab, without any web framework: forms -> validated ``mpmtorch-morph`` overrides,
the CLI in a background subprocess, live progress read back from the run directory, and safe file lookup.

Nothing from the browser reaches a shell: a form becomes a list of ``key=value`` strings, every key from a fixed table
and every value checked against its type and choices (:func:`build_overrides`), passed to :class:`subprocess.Popen`
as an argument list. Files are served only from inside the outputs or upload folders (:func:`safe_path`).
"""

from __future__ import annotations

import math
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Optional

import torch

# Config-group options the form offers: the option files of mpmtorch/configs/<group>/, so a new option shows up
# without an edit here. "image" needs an uploaded file; options that need a particle file or a one-to-one target
# the form cannot give are left out.
_FORM_GROUPS = ("scene", "target", "material", "sim", "control", "loss", "optim", "logging")
_NOT_OFFERED = {"scene": {"file"}, "target": {"scaled_body"}}


def _group_options(group: str) -> tuple[str, ...]:
    folder = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs", group)
    names = sorted(os.path.splitext(f)[0] for f in os.listdir(folder) if f.endswith(".yaml"))
    return tuple(n for n in names if n not in _NOT_OFFERED.get(group, ()))


GROUP_CHOICES = {group: _group_options(group) for group in _FORM_GROUPS}
QUALITIES = ("draft", "balanced", "final")
# Value overrides the form offers, grouped as the config groups: key -> (type, low, high). None = unbounded side.
VALUE_FIELDS = {
    "material.E": (float, 1e-6, 1e9),
    "material.nu": (float, -0.99, 0.499),
    "sim.n_cells": (int, 8, 256),
    "sim.steps": (int, 1, 5000),
    "sim.cfl": (float, 1e-3, 1.0),
    "control.stride": (int, 1, 5000),
    "loss.grid_mass.penalty": (float, 0.0, 1e6),
    "optim.max_iterations": (int, 0, 10000),
    "optim.tol": (float, 0.0, 1.0),
    "optim.step_size": (float, 1e-9, 1e3),
    "optim.lr": (float, 1e-9, 1e3),
    "seed": (int, 0, 2**31 - 1),
}
RUN_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
# Run directories written by the studio that this module also reads back.
CHECKPOINT_PREFIX = "checkpoint_stage"
STUDIO_LOG = "studio_stdout.log"
# Seconds a stopped run gets to exit on SIGTERM before SIGKILL.
STOP_GRACE_S = 5.0


class FormError(ValueError):
    """A form value the studio refuses; the message names the field."""


def _number(key: str, raw) -> str:
    kind, lo, hi = VALUE_FIELDS[key]
    try:
        value = kind(raw) if kind is float else int(str(raw).strip())
    except (TypeError, ValueError):
        raise FormError(f"{key}: {raw!r} is not {'a number' if kind is float else 'an integer'}") from None
    if kind is float and not math.isfinite(value):
        raise FormError(f"{key}: must be finite, got {raw!r}")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise FormError(f"{key}: must be in [{lo}, {hi}], got {value}")
    return repr(value) if kind is float else str(value)


def build_overrides(form: dict, outputs: str, image_paths: Optional[dict] = None) -> list[str]:
    """The ``mpmtorch-morph`` overrides of a form, as a list of ``key=value`` strings (no shell ever sees them).

    form: {"run_name": str, "quality": one of QUALITIES or "", group: option for GROUP_CHOICES, key: number for
    VALUE_FIELDS (missing or "" = the config's value), "resume": bool, "overwrite": bool}.
    image_paths: {"scene": path, "target": path} of uploaded images, required when that group is "image".
    Raises FormError naming the field.
    """
    image_paths = image_paths or {}
    unknown = set(form) - set(GROUP_CHOICES) - set(VALUE_FIELDS) - {"run_name", "quality", "resume", "overwrite"}
    if unknown:
        raise FormError(f"unknown form fields: {sorted(unknown)}")
    name = str(form.get("run_name", "morph"))
    if not RUN_NAME.match(name) or ".." in name:
        raise FormError(f"run_name: {name!r} must be 1-64 letters, digits, '_', '-' or '.', starting with a letter "
                        f"or digit")
    out = [f"output_root={os.path.abspath(outputs)}", f"run_name={name}"]
    for group, choices in GROUP_CHOICES.items():
        option = form.get(group)
        if option in (None, ""):
            continue
        if option not in choices:
            raise FormError(f"{group}: must be one of {list(choices)}, got {option!r}")
        out.append(f"{group}={option}")
        if option == "image":
            path = image_paths.get(group)
            if not path:
                raise FormError(f"{group}=image: upload a PNG for the {group} first")
            key = "scene.body.path" if group == "scene" else "target.region.path"
            out.append(f"{key}={os.path.abspath(path)}")
    quality = form.get("quality") or ""
    if quality:
        if quality not in QUALITIES:
            raise FormError(f"quality: must be one of {list(QUALITIES)}, got {quality!r}")
        out.append(f"quality={quality}")
    for key in VALUE_FIELDS:
        raw = form.get(key)
        if raw is None or (isinstance(raw, str) and not raw.strip()):
            continue
        out.append(f"{key}={_number(key, raw)}")
    if form.get("resume") and form.get("overwrite"):
        raise FormError("resume and overwrite contradict each other")
    if form.get("resume"):
        out.append("resume=true")
    if form.get("overwrite"):
        out.append("overwrite=true")
    for o in out:
        if "\n" in o or "\x00" in o:
            raise FormError(f"override {o!r} holds a control character")
    return out


def command_line(overrides: list[str]) -> str:
    """The equivalent shell command, quoted for copying (the studio itself never runs it through a shell)."""
    return "mpmtorch-morph " + " ".join(shlex.quote(o) for o in overrides)


def argv(overrides: list[str]) -> list[str]:
    """What the studio executes: this interpreter running the CLI module of this very package."""
    return [sys.executable, "-m", "mpmtorch.app.morph", *overrides]


_COMPOSE_LOCK = threading.Lock()


def compose(overrides: list[str]):
    """The config the CLI would run with these overrides (Hydra compose + the CLI's range checks).

    Raises FormError with Hydra's or the validator's message."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from ..app.config import register_configs, validate

    with _COMPOSE_LOCK:
        register_configs()
        try:
            with initialize_config_module(config_module="mpmtorch.configs", version_base="1.3"):
                cfg = hydra_compose(config_name="morph", overrides=overrides)
            validate(cfg)
        except (HydraException, OmegaConfBaseException, ValueError) as exc:
            raise FormError(str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__) from None
    return cfg


def run_dir(overrides: list[str]) -> str:
    root = next(o.split("=", 1)[1] for o in overrides if o.startswith("output_root="))
    name = next(o.split("=", 1)[1] for o in overrides if o.startswith("run_name="))
    return os.path.join(root, name)


# ------------------------------------------------------------------------------------------------ subprocess


@dataclass
class MorphProcess:
    """One ``mpmtorch-morph`` subprocess started by the studio."""

    overrides: list
    directory: str
    proc: subprocess.Popen
    started: float = field(default_factory=time.time)
    stopped_by_user: bool = False

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    @property
    def returncode(self) -> Optional[int]:
        return self.proc.poll()

    def stop(self, grace_s: float = STOP_GRACE_S) -> None:
        """SIGTERM, then SIGKILL after ``grace_s``. Checkpoints are written atomically after every iteration, so the
        directory stays resumable whatever instant the process dies."""
        if not self.running:
            return
        self.stopped_by_user = True
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def log_tail(self, n_chars: int = 4000) -> str:
        path = os.path.join(self.directory, STUDIO_LOG)
        try:
            with open(path, "rb") as f:
                f.seek(0, os.SEEK_END)
                size = f.tell()
                f.seek(max(0, size - n_chars))
                return f.read().decode("utf-8", "replace")
        except OSError:
            return ""


def start(overrides: list[str], threads: Optional[int] = None) -> MorphProcess:
    """Run ``mpmtorch-morph <overrides>`` in the background; stdout and stderr go to ``<run dir>/studio_stdout.log``.

    The child imports mpmtorch from the same folder as this studio (PYTHONPATH), so it runs the same code."""
    directory = run_dir(overrides)
    os.makedirs(directory, exist_ok=True)
    env = dict(os.environ)
    package_root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = package_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    if threads:
        env["OMP_NUM_THREADS"] = str(int(threads))
    log = open(os.path.join(directory, STUDIO_LOG), "ab")
    try:
        proc = subprocess.Popen(argv(overrides), stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                cwd=package_root, env=env, shell=False, start_new_session=True)
    finally:
        log.close()
    return MorphProcess(list(overrides), directory, proc)


# ------------------------------------------------------------------------------------------------ progress


def read_progress(directory: str) -> dict:
    """Progress of a run directory from what the CLI writes: the per-iteration checkpoints (solver history, written
    atomically after every iteration) and, once finished, metrics.json.

    Returns {"losses": [float], "iteration": int, "stages": int, "done": bool, "metrics": dict | None,
    "wall_time_s": the iterations' summed wall time in the checkpoints (s), None without one}."""
    import json

    losses, iteration, stages, wall = [], 0, 0, None
    k = 1
    while True:
        path = os.path.join(directory, f"{CHECKPOINT_PREFIX}{k}.pt")
        if not os.path.isfile(path):
            break
        try:
            data = torch.load(path, map_location="cpu", weights_only=True)
            history = data["solver"]["history"]
        except Exception:  # being replaced at this instant or not a checkpoint: try again next poll
            break
        losses.extend(float(h["loss"]) for h in history)
        wall = (wall or 0.0) + sum(float(h.get("wall_time", 0.0)) for h in history)
        iteration += int(data["solver"]["iteration"])
        stages = k
        k += 1
    metrics = None
    mpath = os.path.join(directory, "metrics.json")
    if os.path.isfile(mpath):
        try:
            with open(mpath) as f:
                metrics = json.load(f)
        except (OSError, ValueError):
            metrics = None
    return {"losses": losses, "iteration": iteration, "stages": stages, "done": metrics is not None,
            "metrics": metrics, "wall_time_s": wall}


def list_runs(outputs: str) -> list[str]:
    """Names of the run directories under ``outputs`` (those with a resolved config), newest first."""
    if not os.path.isdir(outputs):
        return []
    runs = []
    for name in os.listdir(outputs):
        d = os.path.join(outputs, name)
        if os.path.isfile(os.path.join(d, "config_resolved.yaml")) and not os.path.islink(d):
            runs.append((os.path.getmtime(d), name))
    return [n for _, n in sorted(runs, reverse=True)]


def safe_path(root: str, *parts: str) -> Optional[str]:
    """``root/parts...`` if it is an existing regular file inside ``root`` after resolving links and '..';
    None otherwise (the studio's only way from a URL to a file)."""
    base = os.path.realpath(root)
    for p in parts:
        if not p or "\x00" in p or os.path.isabs(p):
            return None
    path = os.path.realpath(os.path.join(base, *parts))
    if os.path.commonpath([base, path]) != base or not os.path.isfile(path):
        return None
    return path
