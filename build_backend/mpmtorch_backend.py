"""PEP 517 build backend of mpmtorch: setuptools.build_meta, compiling against the torch of the target environment.

A C++ extension is tied to the exact torch release (and CPU/CUDA variant) it was compiled against. An isolated build
(pip's default, `python -m build`) runs in a fresh environment holding only the build requirements, so a torch listed
there would be whatever the resolver picks (and a 200 MB - 5 GB install per build), not the torch that will import
the extension. So torch is not a build requirement. Instead every hook that runs setup.py with the extension first
finds the torch of the environment the build is for and appends that environment's import paths to the END of
sys.path: setuptools, wheel and ninja still come from the isolated environment; torch (headers, libraries,
torch.utils.cpp_extension) comes from the target environment, exactly as it will be imported.

The target environment's interpreter, first match wins (each must be the same Python major.minor as this one and
import-find torch):
  1. this process, when torch is importable here (--no-build-isolation builds);
  2. MPMTORCH_TORCH_PYTHON, if set: an interpreter whose torch to build against;
  3. sys.executable run outside the isolation overlay (pip runs the hooks with the target interpreter and hides its
     site-packages through PYTHONPATH, which the probe drops);
  4. the build frontend's interpreter, i.e. the parent process (`python -m build` runs the hooks in a venv of its
     own; Linux only, read from /proc).
The sdist hooks need no torch: they set MPMTORCH_SDIST=1, which makes setup.py skip the extension.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys

from setuptools import build_meta as _orig

_PROBE = r"""
import importlib.util, json, os, sys
spec = importlib.util.find_spec("torch")
out = {"python": list(sys.version_info[:2]), "torch": None, "path": sys.path}
if spec is not None and spec.origin:
    out["torch"] = os.path.dirname(spec.origin)
print(json.dumps(out))
"""

# Variables through which an isolating frontend hides the target environment from the hook process.
_OVERLAY_VARS = ("PYTHONPATH", "PYTHONNOUSERSITE")


def _parent_python() -> str | None:
    """The interpreter of the parent process (the build frontend), as that process saw sys.executable."""
    proc = f"/proc/{os.getppid()}"
    try:
        with open(f"{proc}/cmdline", "rb") as f:
            argv0 = f.read().split(b"\0")[0].decode()
        exe = os.path.basename(os.readlink(f"{proc}/exe"))
    except OSError:
        return None
    # Never run a non-Python parent (a shell would execute the probe's -c argument as shell code).
    python_name = re.compile(r"(python|pypy)[0-9.]*")
    if not python_name.fullmatch(exe) or not python_name.fullmatch(os.path.basename(argv0)):
        return None
    if os.sep in argv0:
        return argv0 if os.path.isabs(argv0) else os.path.join(os.readlink(f"{proc}/cwd"), argv0)
    try:
        with open(f"{proc}/environ", "rb") as f:
            env = dict(kv.split(b"=", 1) for kv in f.read().split(b"\0") if b"=" in kv)
    except OSError:
        return None
    import shutil

    return shutil.which(argv0, path=env.get(b"PATH", b"").decode())


def _probe(python: str) -> dict | None:
    env = {k: v for k, v in os.environ.items() if k not in _OVERLAY_VARS}
    try:
        out = subprocess.run([python, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=60, check=True)
        return json.loads(out.stdout)
    except (OSError, subprocess.SubprocessError, ValueError):
        return None


def _use_target_torch() -> None:
    spec = importlib.util.find_spec("torch")
    if spec is not None:
        where = os.path.dirname(spec.origin or "torch")
        print(f"mpmtorch build: compiling against the target environment's torch in {where} (importable in the "
              "build process: no isolation)", file=sys.stderr)
        return
    candidates = [
        ("MPMTORCH_TORCH_PYTHON", os.environ.get("MPMTORCH_TORCH_PYTHON")),
        ("the hook's interpreter outside the build overlay", sys.executable),
        ("the build frontend's interpreter", _parent_python()),
    ]
    looked, probed = [], set()
    for label, python in candidates:
        if not python or python in probed:
            continue
        probed.add(python)
        found = _probe(python)
        if found is None or found["torch"] is None:
            looked.append(f"{python} ({label}): no torch")
            continue
        if tuple(found["python"]) != sys.version_info[:2]:
            looked.append(f"{python} ({label}): Python {found['python'][0]}.{found['python'][1]}, not this build's "
                          f"{sys.version_info[0]}.{sys.version_info[1]}")
            continue
        sys.path.extend(p for p in found["path"] if p and p not in sys.path)
        print(f"mpmtorch build: compiling against the target environment's torch in {found['torch']} "
              f"(found through {label}: {python})", file=sys.stderr)
        return
    # SystemExit: the frontend shows the message without a traceback of this file.
    raise SystemExit(
        "mpmtorch: the build compiles against the torch of the environment it installs into, and found none; install "
        "the torch you will run first (e.g. `pip install torch==2.13.0`; supported: torch>=2.13,<2.15), or set "
        "MPMTORCH_TORCH_PYTHON to an interpreter that has it. Looked at: " + "; ".join(looked or ["nothing"])
    )


def _with_torch(hook):
    def run(*args, **kwargs):
        _use_target_torch()
        return hook(*args, **kwargs)

    run.__name__ = hook.__name__
    run.__doc__ = hook.__doc__
    return run


def _without_torch(hook):
    def run(*args, **kwargs):
        os.environ["MPMTORCH_SDIST"] = "1"
        try:
            return hook(*args, **kwargs)
        finally:
            os.environ.pop("MPMTORCH_SDIST", None)

    run.__name__ = hook.__name__
    run.__doc__ = hook.__doc__
    return run


def get_requires_for_build_wheel(config_settings=None):
    # setuptools runs setup.py here (for setup_requires), and setup.py needs torch.
    _use_target_torch()
    return _orig.get_requires_for_build_wheel(config_settings) + ["ninja"]


def get_requires_for_build_editable(config_settings=None):
    _use_target_torch()
    return _orig.get_requires_for_build_editable(config_settings) + ["ninja"]


prepare_metadata_for_build_wheel = _with_torch(_orig.prepare_metadata_for_build_wheel)
prepare_metadata_for_build_editable = _with_torch(_orig.prepare_metadata_for_build_editable)
build_wheel = _with_torch(_orig.build_wheel)
build_editable = _with_torch(_orig.build_editable)
get_requires_for_build_sdist = _without_torch(_orig.get_requires_for_build_sdist)
build_sdist = _without_torch(_orig.build_sdist)
