"""Packaging: the torch-version guard in front of the compiled extension, and the build's record of its torch.

The mismatch is simulated in a subprocess, from either side: the running torch reports another version, or the
recorded build (mpmtorch._build_info) names another one. Either way ``import mpmtorch`` must refuse with one sentence
naming both versions and the rebuild command, before mpmtorch._C is loaded.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
import torch

from mpmtorch.ops.extension import mismatch

RUNNING = str(torch.__version__)
OTHER = "2.12.1+cpu" if not RUNNING.startswith("2.12.1") else "2.13.0+cpu"


def _import_mpmtorch(prelude: str, backend: str | None = None) -> subprocess.CompletedProcess:
    """Runs `prelude; import mpmtorch` in a fresh interpreter; prints whether _C got loaded after the attempt."""
    code = textwrap.dedent(prelude) + textwrap.dedent("""
        try:
            import mpmtorch
        finally:
            print("C_LOADED=" + str("mpmtorch._C" in sys.modules))
    """)
    env = {k: v for k, v in os.environ.items() if k != "MPMTORCH_BACKEND"}
    if backend is not None:
        env["MPMTORCH_BACKEND"] = backend
    return subprocess.run([sys.executable, "-c", "import sys\n" + code], capture_output=True, text=True, env=env,
                          timeout=300)


def _refusal(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode != 0, proc.stdout + proc.stderr
    assert "C_LOADED=False" in proc.stdout, "the guard must refuse before mpmtorch._C is loaded"
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("mpmtorch.ops.extension.TorchMismatchError: "), proc.stderr
    return last.split(": ", 1)[1]


def _assert_one_sentence(sentence: str, built: str, running: str) -> None:
    assert f"built with torch {built}" in sentence and f"this environment has torch {running}" in sentence, sentence
    assert "-m pip install" in sentence, sentence
    assert sentence.endswith(".") and sentence.count(". ") == 0 and "\n" not in sentence, sentence


def test_running_torch_differs_from_the_recorded_one():
    proc = _import_mpmtorch(f"""
        import types
        sys.modules["mpmtorch._build_info"] = types.SimpleNamespace(TORCH_VERSION={RUNNING!r}, CUDA_VERSION=None)
        import torch
        torch.__version__ = {OTHER!r}
    """)
    _assert_one_sentence(_refusal(proc), RUNNING, OTHER)


def test_recorded_torch_differs_from_the_running_one():
    proc = _import_mpmtorch(f"""
        import types
        sys.modules["mpmtorch._build_info"] = types.SimpleNamespace(TORCH_VERSION={OTHER!r}, CUDA_VERSION=None)
    """)
    _assert_one_sentence(_refusal(proc), OTHER, RUNNING)


def test_cuda_build_under_cpu_torch_is_refused():
    proc = _import_mpmtorch("""
        import types, torch
        sys.modules["mpmtorch._build_info"] = types.SimpleNamespace(
            TORCH_VERSION=torch.__version__.split("+")[0] + "+cu130", CUDA_VERSION="13.0")
        torch.version.cuda = None
    """)
    assert "(CUDA 13.0)" in _refusal(proc) and "(CPU only)" in proc.stderr


def test_reference_backend_imports_despite_a_mismatch():
    proc = _import_mpmtorch(f"""
        import types
        sys.modules["mpmtorch._build_info"] = types.SimpleNamespace(TORCH_VERSION={OTHER!r}, CUDA_VERSION=None)
    """, backend="reference")
    assert proc.returncode == 0, proc.stderr
    assert "C_LOADED=False" in proc.stdout


@pytest.mark.parametrize("built, built_cuda, running, running_cuda, ok", [
    ("2.13.0+cpu", None, "2.13.0+cpu", None, True),
    ("2.13.0+cpu", None, "2.13+cpu", None, True),             # releases compare as numbers, not text
    ("2.13.0+cpu", None, "2.13.0", "13.0", True),             # CPU kernels load under the CUDA variant
    ("2.14.1+cu130", None, "2.14.1+cpu", None, True),         # a CPU-only build against a CUDA torch
    ("2.14.1+cu130", "13.0", "2.14.1+cu130", "13.0", True),
    ("2.14.1+cu130", "13.0", "2.14.1+cu132", "13.2", True),   # same CUDA major: same runtime soname
    ("2.14.1+cu130", "13.0", "2.14.1+cpu", None, False),      # CUDA kernels need the CUDA libraries
    ("2.14.1+cu126", "12.6", "2.14.1+cu130", "13.0", False),
    ("2.13.0+cpu", None, "2.13.1+cpu", None, False),          # no ABI promise across patch releases
    ("2.13.0+cpu", None, "2.14.0+cpu", None, False),
    ("2.13.0+cpu", None, "2.130.0+cpu", None, False),         # '2.13' is a text prefix of '2.130'
    ("2.14.0.dev20260101+cpu", None, "2.14.0.dev20260102+cpu", None, False),
    ("2.14.0", None, "2.14.0rc1", None, False),
])
def test_version_comparison(built, built_cuda, running, running_cuda, ok):
    assert (mismatch(built, built_cuda, running, running_cuda) is None) == ok


def test_the_build_recorded_the_running_torch():
    """The extension this suite imports was built against the torch it runs under (setup.py writes the record)."""
    try:
        from mpmtorch import _build_info
    except ImportError:
        pytest.skip("mpmtorch/_build_info.py is absent: the extension was built before setup.py recorded it")
    assert _build_info.TORCH_VERSION == RUNNING
    assert _build_info.CUDA_VERSION in (None, torch.version.cuda)


REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BACKEND_DIR = os.path.join(REPO, "build_backend")
needs_checkout = pytest.mark.skipif(not os.path.isdir(BACKEND_DIR), reason="runs in a source checkout only")


@needs_checkout
def test_build_system_requires_no_torch():
    """Isolation must not install a torch of its own: the backend builds against the target environment's."""
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    with open(os.path.join(REPO, "pyproject.toml"), "rb") as f:
        build_system = tomllib.load(f)["build-system"]
    assert build_system["build-backend"] == "mpmtorch_backend" and build_system["backend-path"] == ["build_backend"]
    assert not [r for r in build_system["requires"] if r.lower().startswith("torch")]


@needs_checkout
def test_backend_finds_this_interpreters_torch_outside_an_overlay(monkeypatch):
    sys.path.insert(0, BACKEND_DIR)
    try:
        import mpmtorch_backend
    finally:
        sys.path.remove(BACKEND_DIR)
    # What pip's isolation does to the hook process: PYTHONPATH points at the overlay. The probe must see past it.
    monkeypatch.setenv("PYTHONPATH", "/nonexistent-build-overlay")
    found = mpmtorch_backend._probe(sys.executable)
    assert found is not None and found["torch"] == os.path.dirname(torch.__file__)
    assert tuple(found["python"]) == sys.version_info[:2]
