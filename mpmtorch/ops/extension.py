"""Loading of the compiled extension. Never falls back silently to the pure-torch path.

The extension is tied to the torch release (and CPU/CUDA variant) it was compiled against: loaded under another, it
fails with an undefined symbol or a missing library. setup.py records what it compiled against in
``mpmtorch/_build_info.py``; ``load`` compares that with the running torch first and refuses a mismatch with one
sentence naming both and the rebuild command, without loading ``_C``.
"""

from __future__ import annotations

import os
import re
import sys

BUILD_HINT = (
    "Build it from the repository root with `pip install -e .` (needs torch>=2.13,<2.15 installed first and a C++ "
    "compiler), or select the pure-torch path explicitly by setting MPMTORCH_BACKEND=reference before importing "
    "mpmtorch."
)

_loaded = False
_error: Exception | None = None

_VERSION = re.compile(r"^\s*v?(\d+(?:\.\d+)*)([^+\s]*)(?:\+(\S+))?\s*$")


class TorchMismatchError(ImportError):
    """The compiled extension was built against another torch than the one running."""


def _public(version: str) -> tuple[tuple[int, ...], str]:
    """'2.13.0+cpu' -> ((2, 13), ''): the release as integers without trailing zeros, and the pre/post/dev suffix
    (a nightly '2.14.0.dev20260101' keeps '.dev20260101'). The local label (+cpu, +cu130) is dropped: the variant
    is compared through the CUDA versions instead."""
    match = _VERSION.match(version)
    if match is None:
        raise ValueError(f"not a torch version: {version!r}")
    release = [int(part) for part in match.group(1).split(".")]
    while len(release) > 1 and release[-1] == 0:
        release.pop()
    return tuple(release), match.group(2).lower()


def _cuda_major(cuda: str | None) -> int | None:
    return None if cuda is None else int(cuda.split(".")[0])


def _describe(torch_version: str, cuda: str | None, what: str) -> str:
    return f"torch {torch_version} ({f'CUDA {cuda}' if cuda else what})"


def mismatch(built_torch: str, built_cuda: str | None, running_torch: str, running_cuda: str | None) -> str | None:
    """Why an extension built against (built_torch, built_cuda) cannot load under (running_torch, running_cuda), as
    one sentence with the rebuild command, or None when it can.

    built_cuda is the CUDA of the extension's kernels (None for a CPU-only build, even against a CUDA torch),
    running_cuda is torch.version.cuda. Compatible: the same release (and pre/dev suffix), and for CUDA kernels a
    torch with CUDA of the same major version (the CUDA runtime's soname changes with the major). A CPU-only build
    loads under the CUDA variant of its release.
    """
    same_release = _public(built_torch) == _public(running_torch)
    if same_release and (built_cuda is None or _cuda_major(built_cuda) == _cuda_major(running_cuda)):
        return None
    return (
        f"mpmtorch: the compiled extension was built with {_describe(built_torch, built_cuda, 'CPU kernels only')} "
        f"but this environment has {_describe(running_torch, running_cuda, 'CPU only')}, so it cannot load; rebuild "
        f"it against this torch with {rebuild_command()}."
    )


def rebuild_command() -> str:
    """The command that rebuilds the extension for this interpreter: `pip install -e <root>` where the package sits
    in a source checkout, otherwise `pip install .` run in one."""
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    python = sys.executable or "python3"
    if os.path.exists(os.path.join(root, "setup.py")) and os.path.isdir(os.path.join(root, "csrc")):
        return f"`{python} -m pip install -e {root}`"
    return f"`{python} -m pip install .` in the mpmtorch source folder"


def _check_build_info() -> None:
    """Raises TorchMismatchError if the recorded build does not match the running torch. A build without the record
    (made before it existed) is loaded as it is."""
    import torch

    try:
        from .. import _build_info
    except ImportError:
        return
    reason = mismatch(_build_info.TORCH_VERSION, _build_info.CUDA_VERSION, str(torch.__version__), torch.version.cuda)
    if reason is not None:
        raise TorchMismatchError(reason)


def load() -> bool:
    """Import mpmtorch._C (which registers the ops). Returns False only if MPMTORCH_BACKEND=reference allows it."""
    global _loaded, _error
    if _loaded:
        return True
    import torch  # noqa: F401  (loads libc10 / libtorch, which _C links against)

    try:
        _check_build_info()
    except TorchMismatchError as exc:
        _error = exc
        if os.environ.get("MPMTORCH_BACKEND", "").lower() == "reference":
            return False
        raise
    try:
        from .. import _C  # noqa: F401  (registers torch.ops.mpmtorch.*)
    except ImportError as exc:
        _error = exc
        if os.environ.get("MPMTORCH_BACKEND", "").lower() == "reference":
            return False
        raise ImportError(f"mpmtorch: the compiled extension mpmtorch._C could not be loaded ({exc}). {BUILD_HINT}") from exc
    _loaded = True
    return True


def available() -> bool:
    return _loaded


def require(op: str) -> None:
    if not _loaded:
        hint = "" if isinstance(_error, TorchMismatchError) else f" {BUILD_HINT}"
        raise RuntimeError(
            f"{op}: backend='compiled' needs the compiled extension, which is not loaded ({_error}).{hint}"
        )
