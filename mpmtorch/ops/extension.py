"""Loading of the compiled extension. Never falls back silently to the pure-torch path.

The extension is tied to the torch release (and CPU/CUDA variant) it was compiled against: loaded under another, it
fails with an undefined symbol or a missing library. setup.py records what it compiled against in
``mpmtorch/_build_info.py``; ``load`` compares that with the running torch first and refuses a mismatch with one
sentence naming both and the rebuild command, without loading ``_C``.

The CPU kernels are not in ``_C``: setup.py builds them once per instruction-set level into
``mpmtorch/_cpu_<level>.so`` (baseline and avx2 by default; avx512 and native on request), and ``load`` loads the highest
level the running CPU supports, or the one ``MPMTORCH_CPU_KERNELS=<level>`` names. ``cpu_kernel_level()`` says which.
"""

from __future__ import annotations

import glob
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
_cpu_level: str | None = None

# The CPU kernel levels from the lowest; each runs on every CPU that runs the ones after it.
CPU_LEVEL_ORDER = ("baseline", "avx2", "avx512")

_VERSION = re.compile(r"^\s*v?(\d+(?:\.\d+)*)([^+\s]*)(?:\+(\S+))?\s*$")


class TorchMismatchError(ImportError):
    """The compiled extension was built against another torch than the one running."""


class CpuKernelsError(ImportError):
    """No CPU kernel library of this build can be loaded on this CPU (or the one MPMTORCH_CPU_KERNELS names)."""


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


def choose_cpu_level(built: tuple, supported: list, requested: str | None, native_cpu: str | None,
                     this_cpu: str) -> str:
    """The CPU kernel library to load: ``requested`` (MPMTORCH_CPU_KERNELS) if given, else `native` where it was built
    for this CPU model, else the highest built level this CPU supports. Raises ImportError with a sentence when the
    choice is impossible."""
    def runs_here(level: str) -> bool:
        return this_cpu == native_cpu if level == "native" else level in supported

    if requested:
        if requested not in built:
            raise CpuKernelsError(f"mpmtorch: MPMTORCH_CPU_KERNELS={requested} names a CPU kernel level this build does "
                              f"not have (built: {', '.join(built)}); unset it or pick one of those.")
        if not runs_here(requested):
            where = f"the build machine's CPU ({native_cpu})" if requested == "native" else f"CPUs with {requested}"
            raise CpuKernelsError(f"mpmtorch: MPMTORCH_CPU_KERNELS={requested} picks kernels for {where}, which this CPU "
                              f"({this_cpu}; levels: {', '.join(supported)}) cannot run; unset it to take the highest "
                              "level it supports.")
        return requested
    if "native" in built and runs_here("native"):
        return "native"
    usable = [level for level in CPU_LEVEL_ORDER if level in built and runs_here(level)]
    if not usable:
        raise CpuKernelsError(f"mpmtorch: none of this build's CPU kernel levels ({', '.join(built)}"
                          f"{f' for {native_cpu}' if 'native' in built else ''}) runs on this CPU ({this_cpu}; levels: "
                          f"{', '.join(supported)}); rebuild it with {rebuild_command()} (the default builds the "
                          "portable levels baseline and avx2).")
    return usable[-1]


def this_cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo (platform.processor() elsewhere): what `native` kernels are tied to, and
    what the benchmarks print."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or "unknown"


def _import_core() -> None:
    """Import _C into the global symbol scope: the CPU kernel libraries take thread_status() from it."""
    flags = sys.getdlopenflags()
    sys.setdlopenflags(flags | os.RTLD_GLOBAL)
    try:
        from .. import _C  # noqa: F401  (registers the schema, the autograd and the CUDA kernels)
    finally:
        sys.setdlopenflags(flags)


def _load_cpu_kernels() -> str | None:
    """Load the CPU kernel library of the chosen level; None for a build whose CPU kernels are inside _C."""
    import torch

    try:
        from .. import _build_info
    except ImportError:
        return None
    built = tuple(getattr(_build_info, "CPU_LEVELS", ()))
    if not built:
        return None
    level = choose_cpu_level(built, list(torch.ops.mpmtorch.cpu_levels()), os.environ.get("MPMTORCH_CPU_KERNELS"),
                             getattr(_build_info, "NATIVE_CPU", None), this_cpu_model())
    package = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    paths = sorted(glob.glob(os.path.join(package, f"_cpu_{level}.*so")))
    if not paths:
        raise CpuKernelsError(f"mpmtorch: the CPU kernel library _cpu_{level} that this build records is missing from "
                          f"{package}; rebuild it with {rebuild_command()}.")
    try:
        torch.ops.load_library(paths[0])
    except OSError as exc:
        raise CpuKernelsError(f"mpmtorch: the CPU kernel library {paths[0]} could not be loaded ({exc}); rebuild it with "
                          f"{rebuild_command()}.") from exc
    return level


def cpu_kernel_level() -> str | None:
    """The instruction-set level of the loaded CPU kernels ('baseline', 'avx2', 'avx512' or 'native'); None before
    loading or for a build that has them inside _C."""
    return _cpu_level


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
    global _cpu_level
    try:
        _import_core()
        _cpu_level = _load_cpu_kernels()
    except ImportError as exc:
        _error = exc
        if os.environ.get("MPMTORCH_BACKEND", "").lower() == "reference":
            return False
        if isinstance(exc, CpuKernelsError):
            raise
        raise ImportError(f"mpmtorch: the compiled extension mpmtorch._C could not be loaded ({exc}). {BUILD_HINT}") from exc
    _loaded = True
    return True


def available() -> bool:
    return _loaded


def require(op: str) -> None:
    if not _loaded:
        hint = "" if isinstance(_error, (TorchMismatchError, CpuKernelsError)) else f" {BUILD_HINT}"
        raise RuntimeError(
            f"{op}: backend='compiled' needs the compiled extension, which is not loaded ({_error}).{hint}"
        )
