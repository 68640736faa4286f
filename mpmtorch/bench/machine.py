"""Where a number was measured: CPU model, cores, torch, python, the commit and the compiled extension's build time,
and the load average. Every benchmark and study prints this beside its figures."""

from __future__ import annotations

import glob
import os
import platform
import subprocess
import time
from typing import Optional

import torch

__all__ = ["banner", "build_stamp", "cpu_model", "machine_info"]

PACKAGE_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo (platform.processor() elsewhere)."""
    from ..ops.extension import this_cpu_model

    return this_cpu_model()


def build_stamp() -> str:
    """The commit and the compiled extension's modification time: what these numbers were measured on."""
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=PACKAGE_DIR, capture_output=True,
                             text=True, timeout=10).stdout.strip() or "?"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=PACKAGE_DIR,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        rev, dirty = "?", ""
    so = sorted(glob.glob(os.path.join(PACKAGE_DIR, "_C*.so")))
    built = time.strftime("%Y-%m-%d %H:%M", time.gmtime(os.path.getmtime(so[0]))) if so else "?"
    return f"commit {rev}{' + local changes' if dirty else ''}, extension built {built} UTC"


def machine_info(threads: Optional[int] = 1) -> dict:
    """cpu, cores, torch, python, threads (the torch thread count the caller runs with), build, cpu_kernels (the
    instruction-set level of the loaded CPU kernels), load_avg."""
    from ..ops.extension import cpu_kernel_level

    return {"cpu": cpu_model(), "cores": os.cpu_count(), "torch": torch.__version__,
            "python": platform.python_version(), "threads": threads if threads is not None else torch.get_num_threads(),
            "build": build_stamp(), "cpu_kernels": cpu_kernel_level(), "load_avg": os.getloadavg()}


def banner(info: dict, threads: str, load: bool = True) -> str:
    """One line naming the build and the machine; ``threads`` says how the caller set its threads."""
    text = (f"{info.get('build', '')}; machine: {info['cores']}-core CPU ({info['cpu']}), torch {info['torch']}, "
            f"python {info['python']}, CPU kernels: {info.get('cpu_kernels') or 'in _C'}, {threads}")
    if load:
        text += f", load average at start {', '.join(f'{x:.1f}' for x in info.get('load_avg') or ())}"
    return text
