"""Checkpoints of a control optimization: controls, solver state and counters, written atomically.

A checkpoint is a ``torch.save`` file loaded with ``weights_only=True`` (no code runs on load). It carries a
fingerprint of the problem (config hash, particle count, horizon, control steps and mode); a checkpoint whose
fingerprint differs from the run that wants it, or that cannot be read, is refused with ``CheckpointError``.

A checkpoint cannot lie: version 3 stores a sha256 of its content (:func:`content_digest`: every key, number,
string and tensor byte) that loading recomputes, so a flipped byte is refused instead of resuming from a control
of magnitude 1e183; and every field is checked for its type and range on load (:func:`validate_checkpoint`), so a
crafted file is refused with its path, the field and what is wrong. It also stores the resolved config the run
used, so a resume under another config names the keys that differ (old -> new).

Format versions: 3 is 2 plus the checksum and the config; 2 stores the controls as the state_dict of a
:class:`mpmtorch.control.Control` (any kind, or a ``Controls`` of several); 1 (written before control kinds existed)
stored F controls ``{step: U [N, 2, 2]}`` and loads as the F control of that mode (the fingerprint's ``mode``).
Versions 1 and 2 carry no checksum (a file that carries one is verified whatever its version). Other versions are
refused.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from typing import Any, Mapping, Optional, Sequence

import torch

from .controls import CONTROL_MODES, _all_tensors

FORMAT = "mpmtorch-checkpoint"
VERSION = 3
# Version 1 held {step: U} F controls; it is upgraded on load (see _upgrade_v1). 1 and 2 carry no checksum.
READABLE_VERSIONS = (1, 2, 3)
CHECKSUM_KEY = "sha256"
# Differing config keys listed in a refusal; the rest are counted.
MAX_LISTED_DIFFS = 12


class CheckpointError(ValueError):
    """A checkpoint is corrupt, not ours, or belongs to another problem."""


def config_fingerprint(config: Any) -> str:
    """A stable hash of a JSON-able config (resume-relevant keys only: the caller drops resume/overwrite)."""
    text = json.dumps(config, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def content_digest(obj: Any) -> str:
    """sha256 of a checkpoint-like object: nested dicts (keys sorted by repr), lists, tuples, None, bools, ints,
    floats (exact repr), strings and tensors (dtype, shape and bytes). A key named ``sha256`` at the top is left out
    (it holds the digest)."""
    h = hashlib.sha256()

    def feed(o, top=False):
        if isinstance(o, torch.Tensor):
            t = o.detach().cpu().contiguous()
            h.update(f"T{t.dtype}{list(t.shape)}".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        elif isinstance(o, Mapping):
            items = sorted(((repr(k), v) for k, v in o.items() if not (top and k == CHECKSUM_KEY)))
            h.update(f"D{len(items)}".encode())
            for k, v in items:
                h.update(f"K{len(k)}:{k}".encode())
                feed(v)
        elif isinstance(o, (list, tuple)):
            h.update(f"L{len(o)}".encode())
            for v in o:
                feed(v)
        elif o is None or isinstance(o, (bool, int, float, str)):
            r = f"{type(o).__name__}:{o!r}"
            h.update(f"S{len(r)}:{r}".encode())
        else:
            raise TypeError(f"content_digest: cannot hash a {type(o).__name__}")

    feed(obj, top=True)
    return h.hexdigest()


def creation_mode() -> int:
    """The permission bits a plain ``open(path, "w")`` gives a new file under this process's umask (0o666 less the
    umask). ``tempfile.mkstemp`` creates 0o600 files; the atomic writers (checkpoints here, particle files, pictures)
    set this mode instead, so a run's files follow the umask like every other file of its directory."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # elsewhere: read the umask by setting it, and put it back at once
    os.umask(mask)
    return 0o666 & ~mask


def atomic_torch_save(obj: Any, path: str) -> None:
    """Write ``obj`` to ``path`` so a crash leaves either the old file or the new one, never half of one; the file
    follows the umask."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".pt", dir=directory)
    try:
        os.fchmod(fd, creation_mode())
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def read_error(exc: BaseException) -> str:
    """One line for an exception of torch.load (whose unpickling errors span several lines of advice)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    core = next((line for line in lines if line.startswith("WeightsUnpickler error")), lines[0] if lines else "")
    core = "".join(ch for ch in core if ch.isprintable())
    return f"{type(exc).__name__}: {core[:200]}"


def controls_state(controls, mode: str = "add") -> dict:
    """The state_dict of ``controls``: a Control (any object with state_dict()) or, as before control kinds, a dict
    {step: U [N, 2, 2]} of F controls in ``mode``."""
    if hasattr(controls, "state_dict"):
        return controls.state_dict()
    if isinstance(controls, dict) and all(isinstance(v, torch.Tensor) for v in controls.values()):
        return {"kind": "F", "mode": mode, "controls": {int(k): v.detach().cpu() for k, v in controls.items()}}
    raise TypeError(f"save_checkpoint: controls must be a Control or a {{step: tensor}} dict, got "
                    f"{type(controls).__name__}")


def save_checkpoint(path: str, fingerprint: dict, controls, solver_state: dict, extra: dict | None = None,
                    config: Optional[dict] = None) -> None:
    """controls: a Control (its state_dict is stored) or {step: U [N, 2, 2]} F controls; solver_state: the solver's
    state_dict(); fingerprint: see load_checkpoint; config: the run's resolved config (JSON-able), stored so a resume
    under another config can name the keys that differ."""
    state = controls_state(controls, fingerprint.get("mode", "add"))
    data = {"format": FORMAT, "version": VERSION, "fingerprint": fingerprint, "controls": state,
            "solver": solver_state, "extra": extra or {},
            "config": None if config is None else json.dumps(config, sort_keys=True, default=str)}
    data[CHECKSUM_KEY] = content_digest(data)
    atomic_torch_save(data, path)


# ------------------------------------------------------------------------------------------------- validation


class _Invalid(Exception):
    def __init__(self, field: str, problem: str):
        super().__init__(f"field '{field}' {problem}")


def _shown(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    if isinstance(v, torch.Tensor):
        return f"a {v.dtype} tensor of shape {list(v.shape)}"
    text = repr(v)
    return text if len(text) <= 60 else f"a {type(v).__name__} ({text[:40]}...)"


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _want(cond: bool, field: str, problem: str, value: Any) -> None:
    if not cond:
        raise _Invalid(field, f"{problem}, got {_shown(value)}")


def _check_steps(values: Any, field: str, tail: Optional[tuple] = None) -> None:
    """{step: floating tensor}: integer steps >= 0, finite values, trailing shape ``tail`` if given, one N."""
    _want(isinstance(values, Mapping), field, "must be a dict {control step: tensor}", values)
    n = None
    for k, v in values.items():
        _want(_is_int(k) and k >= 0, f"{field}", "has a key that is not a control step (an integer >= 0)", k)
        where = f"{field}[{k}]"
        _want(isinstance(v, torch.Tensor) and v.is_floating_point(), where, "must be a floating-point tensor", v)
        if tail is not None:
            _want(v.dim() == 1 + len(tail) and tuple(v.shape[1:]) == tail, where,
                  f"must have shape [N, {', '.join(map(str, tail))}]", v)
        _want(n is None or v.shape[0] == n, where, f"must have the N = {n} rows of the other steps", v)
        n = v.shape[0] if v.dim() else n
        if not bool(torch.isfinite(v).all()):
            raise _Invalid(where, "holds non-finite values (NaN or inf)")


def validate_control_state(sd: Any, field: str = "controls") -> None:
    """Types and ranges of a control state_dict (any registered kind); raises ValueError "field 'F' ..."."""
    try:
        _check_control_state(sd, field)
    except _Invalid as exc:
        raise ValueError(str(exc)) from None


def _check_control_state(sd: Any, field: str) -> None:
    _want(isinstance(sd, Mapping), field, "must be a dict (a control's state_dict)", sd)
    kind = sd.get("kind")
    _want(isinstance(kind, str), f"{field}.kind", "must be a control kind (a string)", kind)
    if kind == "controls":
        items = sd.get("controls")
        _want(isinstance(items, Mapping) and len(items) > 0, f"{field}.controls",
              "must be a non-empty dict {name: control state}", items)
        for name, sub in items.items():
            _want(isinstance(name, str), f"{field}.controls", "has a key that is not a control name (string)", name)
            _check_control_state(sub, f"{field}.controls[{name!r}]")
        return
    if kind == "F":
        _want(sd.get("mode") in CONTROL_MODES, f"{field}.mode", f"must be one of {list(CONTROL_MODES)}",
              sd.get("mode"))
        _check_steps(sd.get("controls"), f"{field}.controls", (2, 2))
        return
    if "step_scale" in sd:  # a body control's step in Algorithm 1 (absent in files from before it had one)
        v = sd["step_scale"]
        _want(_is_number(v) and math.isfinite(v) and v > 0, f"{field}.step_scale", "must be a finite number > 0", v)
    if kind == "material":
        for key in ("E0", "nu0"):
            v = sd.get(key)
            _want(isinstance(v, torch.Tensor) and v.is_floating_point() and v.dim() == 1, f"{field}.{key}",
                  "must be a floating-point [N] tensor", v)
            if not bool(torch.isfinite(v).all()):
                raise _Invalid(f"{field}.{key}", "holds non-finite values (NaN or inf)")
        nr = sd.get("nu_range")
        _want(isinstance(nr, (list, tuple)) and len(nr) == 2 and all(_is_number(x) for x in nr),
              f"{field}.nu_range", "must be two numbers", nr)
        _check_steps(sd.get("controls"), f"{field}.controls", (2,))
        return
    # Another registered kind: its own load_state_dict checks its layout; its tensors must be finite here.
    for t in _all_tensors(sd):
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise _Invalid(field, "holds non-finite values (NaN or inf)")


_RECORD_TYPES = {"iteration": "int", "loss": "number", "terms": "terms", "grad_norm": "number",
                 "step_size": "number", "line_search_trials": "count", "accepted": "bool",
                 "rejected_nonfinite": "count", "wall_time": "number", "extra": "dict"}


def _check_value(v: Any, kind: str, field: str) -> None:
    if kind == "int":
        _want(_is_int(v) and v >= 1, field, "must be an integer >= 1", v)
    elif kind == "count":
        _want(_is_int(v) and v >= 0, field, "must be an integer >= 0", v)
    elif kind == "number":
        _want(_is_number(v), field, "must be a number", v)
    elif kind == "bool":
        _want(isinstance(v, bool), field, "must be true or false", v)
    elif kind == "dict":
        _want(isinstance(v, Mapping), field, "must be a dict", v)
    elif kind == "terms":
        _want(isinstance(v, Mapping) and all(isinstance(k, str) and _is_number(x) for k, x in v.items()), field,
              "must be a dict {loss term: number}", v)


def _check_solver_state(sd: Any, field: str = "solver") -> None:
    """The fields solvers share (iteration, converged, history of IterationRecord dicts) and the joint optimizer's
    (optimizer, best_loss, best); a solver's own other keys are its business."""
    _want(isinstance(sd, Mapping), field, "must be a dict (the solver's state_dict)", sd)
    if "iteration" in sd:
        _want(_is_int(sd["iteration"]) and sd["iteration"] >= 0, f"{field}.iteration", "must be an integer >= 0",
              sd["iteration"])
    if "converged" in sd:
        _want(isinstance(sd["converged"], bool), f"{field}.converged", "must be true or false", sd["converged"])
    if "history" in sd:
        history = sd["history"]
        _want(isinstance(history, list), f"{field}.history", "must be a list of iteration records", history)
        for i, rec in enumerate(history):
            where = f"{field}.history[{i}]"
            _want(isinstance(rec, Mapping), where, "must be a dict (an iteration record)", rec)
            unknown = sorted(str(k) for k in rec if k not in _RECORD_TYPES)
            if unknown:
                raise _Invalid(where, f"has unknown keys {unknown} (an iteration record has {list(_RECORD_TYPES)})")
            missing = [k for k in _RECORD_TYPES if k != "extra" and k not in rec]
            if missing:
                raise _Invalid(where, f"lacks the keys {missing}")
            for k, kind in _RECORD_TYPES.items():
                if k in rec:
                    _check_value(rec[k], kind, f"{where}.{k}")
    if "optimizer" in sd:
        _want(sd["optimizer"] is None or isinstance(sd["optimizer"], Mapping), f"{field}.optimizer",
              "must be a torch optimizer's state_dict or null", sd["optimizer"])
    if "best_loss" in sd:
        _want(_is_number(sd["best_loss"]), f"{field}.best_loss", "must be a number", sd["best_loss"])
    if sd.get("best") is not None:
        best = sd["best"]
        _want(isinstance(best, list) and all(isinstance(t, torch.Tensor) for t in best), f"{field}.best",
              "must be a list of tensors or null", best)
        if not all(bool(torch.isfinite(t).all()) for t in best):
            raise _Invalid(f"{field}.best", "holds non-finite values (NaN or inf)")


_FINGERPRINT_TYPES = {"config": str, "stage": "int", "n_particles": "int", "steps": "int", "mode": str,
                      "stride": "int"}


def validate_checkpoint(data: Mapping) -> None:
    """Types and ranges of every field of a loaded checkpoint; raises ValueError "field 'solver.iteration' ..."."""
    try:
        fp = data.get("fingerprint", {})
        _want(isinstance(fp, Mapping), "fingerprint", "must be a dict", fp)
        for k, kind in _FINGERPRINT_TYPES.items():
            if k in fp:
                if kind == "int":
                    _check_value(fp[k], "int", f"fingerprint.{k}")
                else:
                    _want(isinstance(fp[k], kind), f"fingerprint.{k}", "must be a string", fp[k])
        _check_control_state(data.get("controls"), "controls")
        _check_solver_state(data.get("solver", {}))
        extra = data.get("extra", {})
        _want(isinstance(extra, Mapping), "extra", "must be a dict", extra)
        if "done" in extra:
            _check_value(extra["done"], "bool", "extra.done")
        if "initial_loss" in extra:
            _want(_is_number(extra["initial_loss"]) and math.isfinite(extra["initial_loss"]), "extra.initial_loss",
                  "must be a finite number", extra["initial_loss"])
        if "initial_loss_terms" in extra:
            _check_value(extra["initial_loss_terms"], "terms", "extra.initial_loss_terms")
        config = data.get("config")
        _want(config is None or isinstance(config, str), "config", "must be the run's config as JSON text", config)
        if isinstance(config, str):
            try:
                json.loads(config)
            except ValueError:
                raise _Invalid("config", "is not JSON text") from None
    except _Invalid as exc:
        raise ValueError(str(exc)) from None


def _flatten(obj: Any, prefix: str = "") -> dict:
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out or {prefix: {}}
    return {prefix: obj}


def config_diff(old: Mapping, new: Mapping, ignore: Sequence[str] = ()) -> list[tuple[str, Any, Any]]:
    """(key, old value, new value) of the dotted keys that differ between two nested configs, less the keys under
    ``ignore`` (dotted prefixes). A key missing on one side shows as ``<absent>``."""
    a, b = _flatten(old), _flatten(new)

    def ignored(k):
        return any(k == p or k.startswith(p + ".") for p in ignore)

    absent = "<absent>"
    return [(k, a.get(k, absent), b.get(k, absent)) for k in sorted(set(a) | set(b))
            if not ignored(k) and a.get(k, absent) != b.get(k, absent)]


def _describe_diff(diffs: list) -> str:
    def short(v):
        text = json.dumps(v, default=str) if not isinstance(v, str) else v
        return text if len(text) <= 40 else text[:37] + "..."

    listed = ", ".join(f"{k}: {short(o)} -> {short(n)}" for k, o, n in diffs[:MAX_LISTED_DIFFS])
    more = f" and {len(diffs) - MAX_LISTED_DIFFS} more" if len(diffs) > MAX_LISTED_DIFFS else ""
    return listed + more


def _upgrade_v1(data: dict, path: str) -> dict:
    controls = data.get("controls")
    if not isinstance(controls, dict) or not all(isinstance(v, torch.Tensor) for v in controls.values()):
        raise CheckpointError(f"checkpoint {path} (format version 1) has no valid controls")
    mode = data.get("fingerprint", {}).get("mode", "add")
    return {**data, "version": VERSION,
            "controls": {"kind": "F", "mode": mode, "controls": {int(k): v for k, v in controls.items()}}}


def load_checkpoint(path: str, fingerprint: dict, config: Optional[dict] = None,
                    ignore: Sequence[str] = (), fallback_config: Optional[dict] = None) -> dict:
    """Load and verify a checkpoint; raises CheckpointError naming what is wrong. ``data["controls"]`` is a
    control state_dict (version 1 files are upgraded to the F control they held): pass it to the problem's
    ``controls.load_state_dict``.

    Verified: the content checksum, every field's type and range, and the fingerprint. Where the fingerprint's
    config hash differs and ``config`` (this run's resolved config) is given, the config stored in the checkpoint
    (or ``fallback_config``, for files written before checkpoints stored it) is compared key by key: keys under
    ``ignore`` (settings that cannot change the result) do not block, the others are named old -> new."""
    if not os.path.exists(path):
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # any unpickling / zip error means the file is unusable
        raise CheckpointError(f"checkpoint {path} cannot be read ({read_error(exc)}); it is corrupt or not "
                              f"an mpmtorch checkpoint. Delete it (or pass overwrite=true) to start over.") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an mpmtorch checkpoint")
    if not _is_int(data.get("version")) or data.get("version") not in READABLE_VERSIONS:
        raise CheckpointError(f"checkpoint {path} has format version {data.get('version')}; this mpmtorch reads "
                              f"versions {READABLE_VERSIONS}. Resume it with the mpmtorch that wrote it, or pass "
                              f"overwrite=true to start over")
    if CHECKSUM_KEY in data or data["version"] >= 3:
        stored = data.get(CHECKSUM_KEY)
        try:
            actual = content_digest(data)
        except TypeError as exc:
            raise CheckpointError(f"checkpoint {path}: {exc}; it is corrupt or not an mpmtorch checkpoint") from None
        if stored != actual:
            raise CheckpointError(
                f"checkpoint {path}: its content does not match its checksum (sha256 stored "
                f"{str(stored)[:16]}..., computed {actual[:16]}...): the file is corrupt. Delete it (or pass "
                f"overwrite=true) to start over") from None
    if data["version"] == 1:
        data = _upgrade_v1(data, path)
    try:
        validate_checkpoint(data)
    except ValueError as exc:
        if "non-finite" in str(exc) and str(exc).startswith("field 'controls"):
            raise CheckpointError(f"checkpoint {path} holds non-finite controls ({exc}); refusing to load it") \
                from None
        raise CheckpointError(f"checkpoint {path}: {exc}; it is corrupt or was not written by mpmtorch. Delete it "
                              f"(or pass overwrite=true) to start over") from None
    found = data.get("fingerprint", {})
    diffs = [k for k in sorted(set(found) | set(fingerprint)) if found.get(k) != fingerprint.get(k)]
    if diffs == ["config"] and config is not None:
        old = json.loads(data["config"]) if isinstance(data.get("config"), str) else fallback_config
        if old is not None:
            changed = config_diff(old, config, ignore)
            if not changed:
                return data  # only settings that cannot change the result differ
            raise CheckpointError(f"checkpoint {path} belongs to a different problem: the config differs in "
                                  f"{_describe_diff(changed)}. Resume with the same settings, or pass "
                                  f"overwrite=true to start over")
    if diffs:
        detail = ", ".join(f"{k}: checkpoint {found.get(k)!r} vs run {fingerprint.get(k)!r}" for k in diffs)
        raise CheckpointError(f"checkpoint {path} belongs to a different problem ({detail}); resume with the same "
                              f"command, or pass overwrite=true to start over")
    return data


def load_controls_into(controls, data: dict, path: str) -> None:
    """Copy a loaded checkpoint's controls into ``controls`` (in place), as CheckpointError if they do not fit."""
    try:
        controls.load_state_dict(data["controls"])
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"checkpoint {path}: its controls do not fit this run ({exc}); resume with the same "
                              f"command, or pass overwrite=true to start over") from None
