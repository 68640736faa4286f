"""The CPU kernel libraries, one per instruction-set level: which one loads, the refusals, and that every level agrees
with baseline (to rounding: the levels with FMA contract a*b+c; bit for bit in a MPMTORCH_IDENTICAL_LEVELS=1 build)
and gives the same bits for any thread count."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

import mpmtorch  # noqa: F401  (loads the extension)
from mpmtorch.ops import extension
from mpmtorch.ops.extension import CpuKernelsError, choose_cpu_level

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ALL = ("baseline", "avx2", "avx512")


def _built() -> tuple:
    from mpmtorch import _build_info

    return tuple(getattr(_build_info, "CPU_LEVELS", ()))


def test_the_highest_supported_level_is_chosen():
    assert choose_cpu_level(ALL, ["baseline", "avx2", "avx512"], None, None, "cpu A") == "avx512"
    assert choose_cpu_level(ALL, ["baseline", "avx2"], None, None, "cpu A") == "avx2"
    assert choose_cpu_level(ALL, ["baseline"], None, None, "cpu A") == "baseline"
    assert choose_cpu_level(("baseline", "avx2"), ["baseline", "avx2", "avx512"], None, None, "cpu A") == "avx2"


def test_native_kernels_load_only_on_the_cpu_model_they_were_built_on():
    built = ALL + ("native",)
    assert choose_cpu_level(built, ["baseline", "avx2"], None, "cpu A", "cpu A") == "native"
    assert choose_cpu_level(built, ["baseline", "avx2"], None, "cpu A", "cpu B") == "avx2"
    with pytest.raises(CpuKernelsError, match=r"none of this build's CPU kernel levels \(native for cpu A\) runs on "
                                              r"this CPU \(cpu B"):
        choose_cpu_level(("native",), ["baseline"], None, "cpu A", "cpu B")


def test_a_requested_level_is_refused_with_a_sentence_when_it_cannot_run():
    assert choose_cpu_level(ALL, ["baseline", "avx2"], "baseline", None, "cpu A") == "baseline"
    with pytest.raises(CpuKernelsError, match="MPMTORCH_CPU_KERNELS=avx512 picks kernels for CPUs with avx512, which "
                                              "this CPU"):
        choose_cpu_level(ALL, ["baseline", "avx2"], "avx512", None, "cpu A")
    with pytest.raises(CpuKernelsError, match=r"names a CPU kernel level this build does not have \(built: baseline, "
                                              r"avx2, avx512\)"):
        choose_cpu_level(ALL, ["baseline"], "sse9", None, "cpu A")
    with pytest.raises(CpuKernelsError, match="build machine's CPU"):
        choose_cpu_level(ALL + ("native",), ["baseline"], "native", "cpu A", "cpu B")


def test_only_levels_this_cpu_supports_are_reported():
    levels = list(torch.ops.mpmtorch.cpu_levels())
    assert levels[0] == "baseline" and tuple(levels) == ALL[:len(levels)]


def test_the_loaded_level_is_the_one_the_rule_picks_here():
    built = _built()
    if not built:
        pytest.skip("an old build: its CPU kernels are inside _C")
    from mpmtorch import _build_info

    expected = choose_cpu_level(built, list(torch.ops.mpmtorch.cpu_levels()), os.environ.get("MPMTORCH_CPU_KERNELS"),
                                getattr(_build_info, "NATIVE_CPU", None), extension.this_cpu_model())
    assert extension.cpu_kernel_level() == expected
    # The chosen library registered the CPU kernels: an op runs.
    x = torch.full((1, 2), 0.5, dtype=torch.float64)
    mass, _ = torch.ops.mpmtorch.p2g(x, torch.zeros(1, 2, dtype=torch.float64), torch.zeros(1, 2, 2, dtype=torch.float64),
                                     torch.zeros(1, 2, 2, dtype=torch.float64), torch.ones(1, dtype=torch.float64),
                                     torch.ones(1, dtype=torch.float64), [0.0, 0.0], 0.125, [9, 9], 2, 1e-3)
    assert float(mass.sum()) == pytest.approx(1.0, abs=1e-14)


# A forward + backward rollout of the step benchmark's disk (2D) and a small 3D ball, printed as the bytes of its
# loss and gradients, under the level MPMTORCH_CPU_KERNELS names.
ROLLOUT = r"""
import hashlib, json, sys, torch
from mpmtorch.ops.extension import cpu_kernel_level
from mpmtorch.bench.scenes import disk_particles
from mpmtorch.physics.grid import Grid
from mpmtorch.physics.materials import FixedCorotated
from mpmtorch.physics.particles import Particles
from mpmtorch.physics.simulator import Simulator
torch.set_num_threads(int(sys.argv[1]))
out = {"level": cpu_kernel_level()}
for dtype in (torch.float32, torch.float64):
    grid, body = disk_particles(32, dtype=dtype)
    scenes = [(grid, body, (0.0, -9.8))]
    g3 = Grid.cube(12)
    pts = torch.stack(torch.meshgrid(*[torch.arange(0.35, 0.65, g3.dx / 2, dtype=torch.float64)] * 3, indexing="ij"),
                      -1).reshape(-1, 3)
    scenes.append((g3, Particles.uniform(pts.to(dtype).contiguous(), 1.0, g3.dx ** 3 / 8, 1e3, 0.3), (0.0, -9.8, 0.0)))
    for i, (g, b, grav) in enumerate(scenes):
        sim = Simulator(g, [FixedCorotated()], dt=2e-4, gravity=grav)
        F0 = (torch.eye(b.x.shape[1], dtype=dtype) * 1.01).expand(b.n, -1, -1).contiguous().requires_grad_()
        p = Particles(x=b.x, mass=b.mass, vol=b.vol, E=b.E, nu=b.nu, material=b.material, F=F0)
        final = sim.rollout(p, 20).final
        loss = (final.x.sin().sum() + (final.F ** 2).sum())
        loss.backward()
        digest = hashlib.sha256(final.x.detach().numpy().tobytes() + F0.grad.numpy().tobytes()).hexdigest()
        out[f"{dtype}-{i}"] = [digest, float(loss), float(F0.grad.abs().sum())]
print(json.dumps(out))
"""


def _rollout(level: str, threads: int = 1) -> dict:
    # Threads for every op (these scenes are below kMinParticlesForThreads, where ops would run on one thread).
    env = dict(os.environ, MPMTORCH_CPU_KERNELS=level, MPMTORCH_MIN_PARTICLES_FOR_THREADS="0",
               PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-c", ROLLOUT, str(threads)], env=env, capture_output=True, text=True,
                         timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result.pop("level") == level
    return result


def _runnable_levels() -> list:
    from mpmtorch import _build_info

    native_here = getattr(_build_info, "NATIVE_CPU", None) == extension.this_cpu_model()
    return [lv for lv in _built() if lv in torch.ops.mpmtorch.cpu_levels() or (lv == "native" and native_here)]


def test_every_level_agrees_with_baseline_and_is_the_same_for_any_thread_count():
    from mpmtorch import _build_info

    here = _runnable_levels()
    if "baseline" not in here or len(here) < 2:
        pytest.skip(f"needs baseline and another level, both built and runnable here (built {_built()})")
    results = {level: _rollout(level) for level in here}
    base = results["baseline"]
    identical = bool(getattr(_build_info, "IDENTICAL_LEVELS", False))
    for level in here[1:]:
        if identical:
            assert results[level] == base, f"{level} differs from baseline in a MPMTORCH_IDENTICAL_LEVELS=1 build"
            continue
        for key, (_, loss, gsum) in base.items():
            tol = 1e-4 if "float32" in key else 1e-10
            assert results[level][key][1] == pytest.approx(loss, rel=tol), f"{level} {key} loss"
            assert results[level][key][2] == pytest.approx(gsum, rel=tol), f"{level} {key} gradient"
    # Within a level the bits do not depend on the thread count (the strip schedule fixes every sum's order).
    top = here[-1]
    assert _rollout(top, threads=2) == results[top], f"{top}: 2 threads differ from 1"


def test_a_level_this_build_lacks_is_refused_at_import_with_the_sentence():
    env = dict(os.environ, MPMTORCH_CPU_KERNELS="sse9", PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("MPMTORCH_BACKEND", None)
    out = subprocess.run([sys.executable, "-c", "import mpmtorch"], env=env, capture_output=True, text=True,
                         timeout=300, cwd=ROOT)
    if not _built():
        pytest.skip("an old build: its CPU kernels are inside _C")
    assert out.returncode != 0
    assert "MPMTORCH_CPU_KERNELS=sse9 names a CPU kernel level this build does not have" in out.stderr


def _wide_register_uses(path: str) -> int:
    """Instructions of the shared library at ``path`` that touch a 256- or 512-bit register (AVX / AVX-512)."""
    out = subprocess.run(["objdump", "-d", "--no-show-raw-insn", path], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    return sum(1 for line in out.stdout.splitlines() if "%ymm" in line or "%zmm" in line)


def test_the_baseline_kernels_and_the_core_run_on_any_x86_64_cpu():
    import glob
    import platform
    import shutil

    if platform.machine() != "x86_64" or shutil.which("objdump") is None:
        pytest.skip("needs x86-64 and objdump (binutils)")
    if "baseline" not in _built():
        pytest.skip(f"this build has no baseline level (built {_built()})")
    package = os.path.dirname(mpmtorch.__file__)
    core = glob.glob(os.path.join(package, "_C.*so"))
    base = glob.glob(os.path.join(package, "_cpu_baseline.*so"))
    assert core and base
    from mpmtorch import _build_info

    if _build_info.CUDA_VERSION is None:  # nvcc's host stubs are not ours to vet
        assert _wide_register_uses(core[0]) == 0
    assert _wide_register_uses(base[0]) == 0
    # The check can fail: the wide levels do use the wide registers.
    for level in ("avx2", "avx512"):
        wide = glob.glob(os.path.join(package, f"_cpu_{level}.*so"))
        if wide:
            assert _wide_register_uses(wide[0]) > 0
