"""Build of the mpmtorch C++ extension (and its CUDA kernels where torch and nvcc both have CUDA).

Build with `pip install --no-build-isolation .`: an isolated build would fetch another torch than the one that runs.
Environment:
  MPMTORCH_CUDA=0|1|auto   force the CUDA build off / on, or decide from torch.version.cuda and nvcc (default auto)
  MPMTORCH_DEBUG=1         -O0 -g
  MPMTORCH_NATIVE=0        build for a generic x86-64 instead of this CPU (-march=native is the default: the kernels
                           are scalar loops that gain ~20% from it; set 0 to build a wheel for other machines)
"""

import glob
import os
import shutil
import sys

from setuptools import setup

try:
    import torch
    from torch.utils.cpp_extension import BuildExtension, CppExtension, CUDAExtension
except ImportError as exc:  # pragma: no cover - build-time message only
    sys.exit(
        "mpmtorch: building the extension needs torch installed first (pip install torch==2.13.0), and the build "
        f"must run with --no-build-isolation. Import error: {exc}"
    )

HERE = os.path.dirname(os.path.abspath(__file__))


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


def _extension():
    _compiler_or_exit()
    cpu_sources = sorted(glob.glob(os.path.join("csrc", "cpu", "*.cpp"))) + [os.path.join("csrc", "ops.cpp"),
                                                                          os.path.join("csrc", "autograd.cpp")]
    include_dirs = [os.path.join(HERE, "csrc", "include")]
    opt = ["-O0", "-g"] if os.environ.get("MPMTORCH_DEBUG") == "1" else ["-O3"]
    cxx_flags = opt + ["-fvisibility=hidden"] + (["-march=native"] if os.environ.get("MPMTORCH_NATIVE", "1") == "1" else [])
    if _want_cuda():
        # Kernels (*.cu, nvcc, no ATen) and their torch glue (*.cpp, the host compiler): see csrc/cuda/kernels.h.
        cuda_sources = sorted(glob.glob(os.path.join("csrc", "cuda", "*.cu"))) + sorted(
            glob.glob(os.path.join("csrc", "cuda", "*.cpp"))
        )
        print(f"mpmtorch: building CPU + CUDA kernels (torch CUDA {torch.version.cuda}, {len(cuda_sources)} files in csrc/cuda)")
        nvcc_flags = opt + ["--expt-relaxed-constexpr", "-lineinfo"]
        extra_inc = os.environ.get("MPMTORCH_CUDA_EXTRA_INCLUDE")
        if extra_inc:
            include_dirs += extra_inc.split(os.pathsep)
        return CUDAExtension(
            "mpmtorch._C",
            cpu_sources + cuda_sources,
            include_dirs=include_dirs,
            define_macros=[("MPMTORCH_WITH_CUDA", "1")],
            extra_compile_args={"cxx": cxx_flags, "nvcc": nvcc_flags},
            py_limited_api=False,
        )
    print("mpmtorch: building CPU kernels only (torch has no CUDA or nvcc was not found)")
    return CppExtension(
        "mpmtorch._C",
        cpu_sources,
        include_dirs=include_dirs,
        extra_compile_args={"cxx": cxx_flags},
    )


setup(
    ext_modules=[_extension()],
    cmdclass={"build_ext": BuildExtension.with_options(use_ninja=shutil.which("ninja") is not None)},
)
