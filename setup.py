"""Build of the mpmtorch C++ extension (and its CUDA kernels where torch and nvcc both have CUDA).

`pip install .`, `pip install -e .` and `python -m build` compile against the torch already installed in the target
environment, with or without build isolation: the in-tree backend (build_backend/mpmtorch_backend.py) makes that
torch importable here instead of installing one into the isolated build environment. Supported: torch>=2.13,<2.15.

The build records what it compiled against in mpmtorch/_build_info.py, beside the extension (in the wheel too), and
`import mpmtorch` refuses a different torch before loading the extension. The wheel's version names its variant with
a local label: 0.1.0+torch2.13.0.cpu, 0.1.0+torch2.14.1.cu130.

Environment:
  MPMTORCH_CUDA=0|1|auto   force the CUDA build off / on, or decide from torch.version.cuda and nvcc (default auto)
  MPMTORCH_DEBUG=1         -O0 -g (the default is -O3 -g0: no debug info, which would cost ~40% of the compile)
  MPMTORCH_CPU_LEVELS=...  the instruction-set levels to build CPU kernel libraries for, comma-separated, from
                           baseline, avx2, avx512, native (default on x86-64: baseline,avx2; elsewhere baseline).
                           avx512 is not in the default: its 512-bit lanes gain only in float64 (1.05-1.20x over
                           avx2: README, CPU kernel levels) and each level adds a full compile of csrc/cpu.
                           `none` builds _C alone, without CPU kernels: .ci/cuda_compile_check.sh uses it to check
                           the CUDA kernels without compiling csrc/cpu (such a build runs no op on a CPU tensor)
  MPMTORCH_NATIVE=1        shorthand for MPMTORCH_CPU_LEVELS=native: kernels for this CPU only (-march=native)
  MPMTORCH_IDENTICAL_LEVELS=1  compile every level with -ffp-contract=off and without the SIMD lanes
                           (csrc/cpu/lanes.h): all levels then give the same bits on the same input, running the
                           scalar loops (the baseline level is ~2x slower than avx2: README, CPU kernel levels)
  MPMTORCH_TRACE_REGIONS=1 time the CPU kernels' parallel regions per thread (csrc/cpu/region_trace.h): the
                           build then writes its events to the file MPMTORCH_TRACE_FILE names at process exit, for
                           scripts/region_trace.py; a build without it compiles no tracing at all
  MPMTORCH_SDIST=1         set by the build backend for sdists: metadata and sources only, no torch needed

CPU kernels. _C (the op schema, the autograd, the CUDA kernels) is built for the compiler's baseline target. The CPU
kernels (csrc/cpu/*.cpp) are built once per instruction-set level into their own libraries, mpmtorch/_cpu_<level>.so,
and mpmtorch/ops/extension.py loads the highest level this CPU supports at import (MPMTORCH_CPU_KERNELS=<level>
picks one). Each level keeps the compiler's floating-point contraction (a*b+c as one FMA where the level has FMA), so
the avx2 / avx512 / native levels agree with baseline to rounding, not bit for bit; results are bit-identical across
thread counts at every level, and across levels with MPMTORCH_IDENTICAL_LEVELS=1.
"""

import glob
import os
import platform
import re
import shutil
import sys

from setuptools import setup

HERE = os.path.dirname(os.path.abspath(__file__))
SDIST = os.environ.get("MPMTORCH_SDIST") == "1"


def _base_version() -> str:
    # One source of the version: mpmtorch/__init__.py (read as text: importing it would load the extension).
    with open(os.path.join(HERE, "mpmtorch", "__init__.py")) as f:
        match = re.search(r'^__version__ = "([^"]+)"', f.read(), re.M)
    if match is None:
        sys.exit("mpmtorch: no __version__ = \"...\" line in mpmtorch/__init__.py")
    return match.group(1)


if SDIST:
    setup(version=_base_version())
else:
    try:
        import torch
        from torch.utils.cpp_extension import BuildExtension, CppExtension, CUDAExtension
    except ImportError as exc:  # pragma: no cover - build-time message only
        sys.exit(
            "mpmtorch: building the extension needs torch installed first in the environment it installs into "
            f"(e.g. pip install torch==2.13.0; supported: torch>=2.13,<2.15). Import error: {exc}"
        )


def _compiler_or_exit() -> None:
    cxx = os.environ.get("CXX", "c++")
    if shutil.which(cxx) is None and shutil.which("g++") is None:
        sys.exit(
            f"mpmtorch: no C++ compiler found (looked for '{cxx}' and 'g++'). Install one, e.g. "
            "`apt-get install g++`, or set CXX."
        )


def _want_cuda() -> bool:
    choice = os.environ.get("MPMTORCH_CUDA", "auto").lower()
    has_torch_cuda = torch.version.cuda is not None
    nvcc = shutil.which("nvcc") or (
        os.path.join(os.environ["CUDA_HOME"], "bin", "nvcc") if os.environ.get("CUDA_HOME") else None
    )
    if choice == "0":
        return False
    if choice == "1":
        if not has_torch_cuda or nvcc is None:
            sys.exit("mpmtorch: MPMTORCH_CUDA=1 but torch has no CUDA or nvcc was not found.")
        return True
    return has_torch_cuda and nvcc is not None and os.path.exists(nvcc)


# Compiler flags of each CPU kernel level. The x86-64 levels are the psABI's microarchitecture levels.
CPU_LEVEL_FLAGS = {
    "baseline": [],  # the compiler's default target: any CPU of the architecture (SSE2 on x86-64)
    "avx2": ["-march=x86-64-v3"],  # AVX2, FMA, BMI1/2, F16C: Intel Haswell (2013) and AMD Zen on
    "avx512": ["-march=x86-64-v4"],  # AVX-512 F/BW/CD/DQ/VL: Intel Skylake-SP (2017) and AMD Zen 4 on
    "native": ["-march=native"],  # the build machine's CPU only
}


def _cpu_levels() -> list:
    if os.environ.get("MPMTORCH_NATIVE") == "1":
        return ["native"]
    x86 = platform.machine().lower() in ("x86_64", "amd64")
    default = "baseline,avx2" if x86 else "baseline"
    levels = [v.strip() for v in os.environ.get("MPMTORCH_CPU_LEVELS", default).split(",") if v.strip()]
    if levels == ["none"]:
        return []  # _C alone: a compile check of the CUDA kernels (.ci/cuda_compile_check.sh), never a usable CPU build
    unknown = [v for v in levels if v not in CPU_LEVEL_FLAGS]
    if unknown or not levels:
        sys.exit(f"mpmtorch: MPMTORCH_CPU_LEVELS={os.environ.get('MPMTORCH_CPU_LEVELS')!r} names no known level "
                 f"(known: {', '.join(CPU_LEVEL_FLAGS)}; e.g. MPMTORCH_CPU_LEVELS=baseline,avx2).")
    if not x86 and any(v in ("avx2", "avx512") for v in levels):
        sys.exit(f"mpmtorch: the avx2 / avx512 kernel levels are for x86-64 CPUs; this is {platform.machine()}. "
                 "Build baseline (the default here) or native.")
    return sorted(set(levels), key=list(CPU_LEVEL_FLAGS).index)


def _opt_flags() -> list:
    # -g0: Python's own CFLAGS (which setuptools passes first) often hold -g, and debug info for these template-heavy
    # kernels costs ~40% of the compile (substep_cpu.cpp at avx2: 101 s -> 59 s, the same machine code) and 14x the
    # object size. MPMTORCH_DEBUG=1 keeps it.
    return ["-O0", "-g"] if os.environ.get("MPMTORCH_DEBUG") == "1" else ["-O3", "-g0"]


def _level_sources(level: str) -> list:
    """One-line sources build/cpu_levels/<level>/<name>.cpp that #include csrc/cpu/<name>.cpp: every level compiles
    the same kernels, and distinct source paths give each level its own object files, so an incremental build
    recompiles nothing that did not change (one shared path would make each level overwrite the previous one's)."""
    sources = []
    for src in sorted(glob.glob(os.path.join("csrc", "cpu", "*.cpp"))):
        wrapper = os.path.join("build", "cpu_levels", level, os.path.basename(src))
        text = f'// Generated by setup.py: the {level} build of {src}.\n#include "{os.path.join(HERE, src)}"\n'
        os.makedirs(os.path.dirname(wrapper), exist_ok=True)
        if not os.path.exists(wrapper) or open(wrapper).read() != text:  # unchanged: keep its time stamp
            with open(wrapper, "w") as f:
                f.write(text)
        sources.append(wrapper)
    return sources


def _cpu_kernel_extension(level: str, include_dirs: list):
    """mpmtorch._cpu_<level>: the CPU kernels and their registration, for one instruction-set level. It has no module
    init function (it is loaded with torch.ops.load_library, not imported) and takes thread_status() from _C."""
    # FMA contraction is worth 9-14% per step at the avx2 level (measured: README, CPU kernel levels); without it the
    # levels compute the same operations in the same order and give the same bits. The SIMD lanes of the avx2 level
    # (csrc/cpu/lanes.h) are left out then too, so that promise does not rest on their operation order.
    identical = (["-ffp-contract=off", "-DMPMTORCH_IDENTICAL_LEVELS"]
                 if os.environ.get("MPMTORCH_IDENTICAL_LEVELS") == "1" else [])
    traced = ["-DMPMTORCH_TRACE_REGIONS"] if os.environ.get("MPMTORCH_TRACE_REGIONS") == "1" else []
    return CppExtension(
        f"mpmtorch._cpu_{level}",
        _level_sources(level),
        include_dirs=include_dirs,
        extra_compile_args={"cxx": _opt_flags() + ["-fvisibility=hidden", "-fopenmp"] + identical + traced
                            + CPU_LEVEL_FLAGS[level]},
        # torch's libgomp.so.1 is already loaded when this library is, so the process keeps one OpenMP runtime.
        extra_link_args=["-fopenmp"],
    )


def _extensions(with_cuda: bool, levels: list) -> list:
    _compiler_or_exit()
    core_sources = [os.path.join("csrc", name) for name in ("ops.cpp", "autograd.cpp", "rollout.cpp")]
    include_dirs = [os.path.join(HERE, "csrc", "include")]
    opt = _opt_flags()
    cxx_flags = opt + ["-fvisibility=hidden"]
    kernels = [_cpu_kernel_extension(level, include_dirs) for level in levels]
    print(f"mpmtorch: CPU kernel levels: {', '.join(levels) or 'none (no op runs on a CPU tensor in this build)'}")
    if with_cuda:
        # Kernels (*.cu, nvcc, no ATen) and their torch glue (*.cpp, the host compiler): see csrc/cuda/kernels.h.
        cuda_sources = sorted(glob.glob(os.path.join("csrc", "cuda", "*.cu"))) + sorted(
            glob.glob(os.path.join("csrc", "cuda", "*.cpp"))
        )
        print(f"mpmtorch: building CPU + CUDA kernels (torch CUDA {torch.version.cuda}, {len(cuda_sources)} files in csrc/cuda)")
        # nvcc takes no -g0 (and adds no host debug info unless given -g).
        nvcc_flags = [f for f in opt if f != "-g0"] + ["--expt-relaxed-constexpr", "-lineinfo"]
        extra_inc = os.environ.get("MPMTORCH_CUDA_EXTRA_INCLUDE")
        if extra_inc:
            include_dirs += extra_inc.split(os.pathsep)
        else:
            # torch's pip wheels bring the CUDA headers torch's own headers include in nvidia/cu<major>/include,
            # beside torch, where nvcc does not look.
            wheel_inc = os.path.join(os.path.dirname(os.path.dirname(torch.__file__)), "nvidia",
                                     "cu" + torch.version.cuda.split(".")[0], "include")
            if os.path.isdir(wheel_inc):
                include_dirs.append(wheel_inc)
        return [CUDAExtension(
            "mpmtorch._C",
            core_sources + cuda_sources,
            include_dirs=include_dirs,
            define_macros=[("MPMTORCH_WITH_CUDA", "1")],
            extra_compile_args={"cxx": cxx_flags, "nvcc": nvcc_flags},
            py_limited_api=False,
        )] + kernels
    print("mpmtorch: building CPU kernels only (torch has no CUDA or nvcc was not found)")
    return [CppExtension("mpmtorch._C", core_sources, include_dirs=include_dirs,
                         extra_compile_args={"cxx": cxx_flags})] + kernels


def _cpu_model() -> str:
    """The build machine's CPU model name (recorded for `native` kernels, which run only on that model)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _variant(with_cuda: bool, levels: list) -> str:
    """'cpu' or 'cu<major><minor>' (the CUDA the kernels were compiled with), as torch names its wheels, with '.native'
    added when the CPU kernels run only on the build machine's CPU model."""
    device = "cu" + torch.version.cuda.replace(".", "") if with_cuda else "cpu"
    return device + (".native" if "native" in levels else "")


def _build_info(with_cuda: bool, levels: list) -> str:
    return (
        "# Written by setup.py when the extension was built; read by mpmtorch/ops/extension.py before it loads _C.\n"
        f"TORCH_VERSION = {torch.__version__!r}  # torch.__version__ the extension was compiled against\n"
        f"CUDA_VERSION = {torch.version.cuda if with_cuda else None!r}  # CUDA of its kernels; None: CPU kernels only\n"
        f"CPU_LEVELS = {tuple(levels)!r}  # the CPU kernel libraries built (mpmtorch/_cpu_<level>.so)\n"
        f"NATIVE_CPU = {(_cpu_model() if 'native' in levels else None)!r}  # the only CPU model `native` kernels run on\n"
        f"IDENTICAL_LEVELS = {os.environ.get('MPMTORCH_IDENTICAL_LEVELS') == '1'!r}  # levels built without FMA "
        "contraction (same bits at every level)\n"
    )


def _build_ext_class(with_cuda: bool, levels: list):
    class BuildExtensionWithInfo(BuildExtension.with_options(use_ninja=shutil.which("ninja") is not None)):
        """Writes mpmtorch/_build_info.py beside the built extension: in build_lib (so in the wheel) and, for in-place
        and editable builds, beside the copy in the source tree."""

        def finalize_options(self):
            super().finalize_options()
            # Object files in a folder that outlives the build (ninja then recompiles only what changed): pip's
            # editable builds (PEP 660) otherwise compile into a fresh temporary folder each time, so every
            # `pip install -e .` recompiled every kernel level from scratch.
            if "build_temp" not in self.distribution.get_option_dict("build_ext"):  # --build-temp still wins
                self.build_temp = os.path.join(HERE, "build", "objects")

        def run(self):
            super().run()
            info = _build_info(with_cuda, levels)
            dirs = {os.path.dirname(os.path.join(self.build_lib, self.get_ext_filename("mpmtorch._C")))}
            if self.inplace or self.editable_mode:
                dirs.add(self.get_finalized_command("build_py").get_package_dir("mpmtorch"))
            for d in dirs:
                os.makedirs(d, exist_ok=True)
                with open(os.path.join(d, "_build_info.py"), "w") as f:
                    f.write(info)

    return BuildExtensionWithInfo


if not SDIST:
    WITH_CUDA = _want_cuda()
    LEVELS = _cpu_levels()
    setup(
        version=f"{_base_version()}+torch{torch.__version__.split('+')[0]}.{_variant(WITH_CUDA, LEVELS)}",
        ext_modules=_extensions(WITH_CUDA, LEVELS),
        cmdclass={"build_ext": _build_ext_class(WITH_CUDA, LEVELS)},
    )
