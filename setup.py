"""Build of the mpmtorch C++ extension (and its CUDA kernels where torch and nvcc both have CUDA).

`pip install .`, `pip install -e .` and `python -m build` compile against the torch already installed in the target
environment, with or without build isolation: the in-tree backend (build_backend/mpmtorch_backend.py) makes that
torch importable here instead of installing one into the isolated build environment. Supported: torch>=2.13,<2.15.

The build records what it compiled against in mpmtorch/_build_info.py, beside the extension (in the wheel too), and
`import mpmtorch` refuses a different torch before loading the extension. The wheel's version names its variant with
a local label: 0.1.0+torch2.13.0.cpu, 0.1.0+torch2.14.1.cu130.

Environment:
  MPMTORCH_CUDA=0|1|auto   force the CUDA build off / on, or decide from torch.version.cuda and nvcc (default auto)
  MPMTORCH_DEBUG=1         -O0 -g
  MPMTORCH_NATIVE=0        build for a generic x86-64 instead of this CPU (-march=native is the default: the kernels
                           are scalar loops that gain ~20% from it; set 0 to build a wheel for other machines)
  MPMTORCH_SDIST=1         set by the build backend for sdists: metadata and sources only, no torch needed
"""

import glob
import os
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


def _extension(with_cuda: bool):
    _compiler_or_exit()
    cpu_sources = sorted(glob.glob(os.path.join("csrc", "cpu", "*.cpp"))) + [os.path.join("csrc", "ops.cpp"),
                                                                          os.path.join("csrc", "autograd.cpp")]
    include_dirs = [os.path.join(HERE, "csrc", "include")]
    opt = ["-O0", "-g"] if os.environ.get("MPMTORCH_DEBUG") == "1" else ["-O3"]
    cxx_flags = opt + ["-fvisibility=hidden"] + (["-march=native"] if os.environ.get("MPMTORCH_NATIVE", "1") == "1" else [])
    if with_cuda:
        # Kernels (*.cu, nvcc, no ATen) and their torch glue (*.cpp, the host compiler): see csrc/cuda/kernels.h.
        cuda_sources = sorted(glob.glob(os.path.join("csrc", "cuda", "*.cu"))) + sorted(
            glob.glob(os.path.join("csrc", "cuda", "*.cpp"))
        )
        print(f"mpmtorch: building CPU + CUDA kernels (torch CUDA {torch.version.cuda}, {len(cuda_sources)} files in csrc/cuda)")
        nvcc_flags = opt + ["--expt-relaxed-constexpr", "-lineinfo"]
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


def _variant(with_cuda: bool) -> str:
    """'cpu' or 'cu<major><minor>' (the CUDA the kernels were compiled with), as torch names its wheels."""
    return "cu" + torch.version.cuda.replace(".", "") if with_cuda else "cpu"


def _build_info(with_cuda: bool) -> str:
    return (
        "# Written by setup.py when the extension was built; read by mpmtorch/ops/extension.py before it loads _C.\n"
        f"TORCH_VERSION = {torch.__version__!r}  # torch.__version__ the extension was compiled against\n"
        f"CUDA_VERSION = {torch.version.cuda if with_cuda else None!r}  # CUDA of its kernels; None: CPU kernels only\n"
    )


def _build_ext_class(with_cuda: bool):
    class BuildExtensionWithInfo(BuildExtension.with_options(use_ninja=shutil.which("ninja") is not None)):
        """Writes mpmtorch/_build_info.py beside the built extension: in build_lib (so in the wheel) and, for in-place
        and editable builds, beside the copy in the source tree."""

        def run(self):
            super().run()
            info = _build_info(with_cuda)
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
    setup(
        version=f"{_base_version()}+torch{torch.__version__.split('+')[0]}.{_variant(WITH_CUDA)}",
        ext_modules=[_extension(WITH_CUDA)],
        cmdclass={"build_ext": _build_ext_class(WITH_CUDA)},
    )
