"""Loading of the compiled extension. Never falls back silently to the pure-torch path."""

from __future__ import annotations

import os

BUILD_HINT = (
    "Build it from the repository root with `pip install --no-build-isolation -e .` (needs torch==2.13.0 and a C++ "
    "compiler), or select the pure-torch path explicitly by setting MPMTORCH_BACKEND=reference before importing "
    "mpmtorch."
)

_loaded = False
_error: Exception | None = None


def load() -> bool:
    """Import mpmtorch._C (which registers the ops). Returns False only if MPMTORCH_BACKEND=reference allows it."""
    global _loaded, _error
    if _loaded:
        return True
    import torch  # noqa: F401  (loads libc10 / libtorch, which _C links against)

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
        raise RuntimeError(
            f"{op}: backend='compiled' needs the compiled extension, which is not loaded ({_error}). {BUILD_HINT}"
        )
