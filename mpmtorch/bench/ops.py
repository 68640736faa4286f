"""Benchmark of the core ops: forward and forward+backward time, compiled kernels against the pure-torch reference,
in the same run and on the same inputs.

Run ``mpmtorch-bench`` (or ``python -m mpmtorch.bench``); ``--help`` lists the flags. The default sweeps every entry
of :data:`BENCHMARKS` over N in {1e3, 1e4, 1e5} particles and grids of 64^2, 128^2 and 256^2 nodes, and prints one
row per (op, N, grid) with both backends and the ratio reference / compiled. ``--json`` prints one JSON object per
(op, backend, N, grid) instead.

Scene: the world square [0, 1]^2 holds a grid of ``res`` nodes per axis (dx = 1 / res, quadratic B-spline) and a
disk of radius 0.3 at its centre filled uniformly with N particles (particles per cell = N dx^2 / (pi 0.3^2)), the
shape of a typical body, not particles spread over the whole domain. Velocities, APIC matrices and deformation
gradients are small random perturbations of rest; the stress is the fixed-corotated stress of F.

Timing: wall clock (``time.perf_counter``) on the CPU, CUDA events after ``torch.cuda.synchronize`` on the GPU;
each measurement is the median of its repeats after one warm-up call. Forward runs under ``torch.no_grad()``;
forward+backward runs the op on leaves that require grad and ``torch.autograd.grad`` of all outputs with fixed
random cotangents. Without ``--repeats`` the number of repeats adapts to ~0.2 s per measurement (3 to 25); a call
slower than 0.33 s (the reference at 1e5 particles) is timed as often as fits 1 s, at least once.

Memory (``peak_mem_mb``): on CUDA the growth of ``torch.cuda.max_memory_allocated`` over one forward+backward
(``mem_kind: "cuda_peak"``). On the CPU, where no allocator statistic exists, the bytes the op keeps alive between
forward and backward: every tensor autograd saves for the backward (found with
``torch.autograd.graph.saved_tensors_hooks``, counted once per storage; saved inputs count too) plus the outputs
(``mem_kind: "saved+outputs"``). Transient scratch inside a kernel (e.g. the grids the fused substep rebuilds in
its backward) is not in the CPU figure.

Adding an entry (e.g. a whole ``Simulator`` step): write ``setup(scene, backend) -> Case`` and decorate it with
``@register("step")``; the sweep, timing, memory and output code pick it up. See the ``step`` note at the end of the
table below.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import statistics
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import torch

from ..ops import extension as _extension
from ..ops import functions as _ops
from ..ops.functions import BACKENDS
from .meters import SavedBytes
from .scenes import random_disk_points

__all__ = ["BENCHMARKS", "Case", "Scene", "make_scene", "register", "run", "main"]

DISK_CENTRE = (0.5, 0.5)
DISK_RADIUS = 0.3
ORDER = 2
DT = 1e-4
TIME_BUDGET_S = 0.2  # per measurement, when --repeats is not given
MIN_REPEATS, MAX_REPEATS = 3, 25
SLOW_BUDGET_S = 1.0  # a call slower than TIME_BUDGET_S / MIN_REPEATS gets at most this much timed, >= 1 repeat
DEFAULT_N = (1_000, 10_000, 100_000)
DEFAULT_GRID = (64, 128, 256)


# ------------------------------------------------------------------------------------------------ scene


@dataclass
class Scene:
    """One benchmark configuration: N particles in a disk inside a res x res grid on [0, 1]^2.

    x, v [N, 2]; C, F, stress [N, 2, 2]; mass, vol, mu, lam [N]; material [N] int32 (all fixed-corotated).
    """

    n: int
    res: tuple[int, int]
    dtype: torch.dtype
    device: torch.device
    origin: tuple[float, float]
    dx: float
    x: torch.Tensor
    v: torch.Tensor
    C: torch.Tensor
    F: torch.Tensor
    stress: torch.Tensor
    mass: torch.Tensor
    vol: torch.Tensor
    mu: torch.Tensor
    lam: torch.Tensor
    material: torch.Tensor

    @property
    def particles_per_cell(self) -> float:
        return self.n * self.dx**2 / (math.pi * DISK_RADIUS**2)


def make_scene(n: int, res: int, dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu",
               seed: int = 0) -> Scene:
    gen = torch.Generator().manual_seed(seed)
    dx = 1.0 / res
    x = random_disk_points(n, DISK_RADIUS, DISK_CENTRE, gen)
    area = math.pi * DISK_RADIUS**2
    rho = 1.0
    eye = torch.eye(2, dtype=torch.float64)
    F = eye + 0.05 * torch.randn(n, 2, 2, generator=gen, dtype=torch.float64)
    t = dict(
        x=x,
        v=0.1 * torch.randn(n, 2, generator=gen, dtype=torch.float64),
        C=0.1 * torch.randn(n, 2, 2, generator=gen, dtype=torch.float64),
        F=F,
        mass=torch.full((n,), rho * area / max(n, 1), dtype=torch.float64),
        vol=torch.full((n,), area / max(n, 1), dtype=torch.float64),
        mu=torch.full((n,), 1e3, dtype=torch.float64),
        lam=torch.full((n,), 1e3, dtype=torch.float64),
    )
    t = {k: v.to(dtype=dtype, device=device).contiguous() for k, v in t.items()}
    material = torch.zeros(n, dtype=torch.int32, device=device)
    with torch.no_grad():
        stress = _ops.kirchhoff_stress(t["F"], t["mu"], t["lam"], material,
                                       backend=_setup_backend(torch.device(device))).contiguous()
    return Scene(n=n, res=(res, res), dtype=dtype, device=torch.device(device), origin=(0.0, 0.0), dx=dx,
                 stress=stress, material=material, **t)


# ------------------------------------------------------------------------------------------------ entry table


@dataclass
class Case:
    """What one benchmark entry times: ``fn(*inputs)`` returns a tensor or a tuple of tensors; ``inputs`` are its
    tensor arguments and ``differentiable`` flags those the forward+backward differentiates."""

    fn: Callable[..., torch.Tensor | tuple[torch.Tensor, ...]]
    inputs: Sequence[torch.Tensor]
    differentiable: Sequence[bool]


@dataclass(frozen=True)
class Benchmark:
    name: str
    setup: Callable[[Scene, str], Case]
    uses_grid: bool = True  # False: timed once per N (the grid size does not enter)


BENCHMARKS: dict[str, Benchmark] = {}


def register(name: str, uses_grid: bool = True):
    """Decorator adding ``setup(scene, backend) -> Case`` to :data:`BENCHMARKS` under ``name``."""

    def deco(setup: Callable[[Scene, str], Case]):
        BENCHMARKS[name] = Benchmark(name, setup, uses_grid)
        return setup

    return deco


def _setup_backend(device: torch.device) -> str:
    """Backend for building inputs (not timed): compiled where it has kernels for the device."""
    key = "CUDA" if device.type == "cuda" else "CPU"
    if _extension.available() and torch._C._dispatch_has_kernel_for_dispatch_key("mpmtorch::p2g", key):
        return "compiled"
    return "reference"


def _particle_inputs(s: Scene):
    return [s.x, s.v, s.C, s.stress, s.mass, s.vol]


def _grid_velocity(grid_mass: torch.Tensor, grid_mom: torch.Tensor) -> torch.Tensor:
    """mv / m where m > 0, else 0: the division of a grid update, kept in torch (the same for both backends)."""
    active = grid_mass > 0
    safe = torch.where(active, grid_mass, torch.ones_like(grid_mass))
    return torch.where(active[..., None], grid_mom / safe[..., None], torch.zeros_like(grid_mom))


@register("p2g")
def _p2g(s: Scene, backend: str) -> Case:
    def fn(x, v, C, stress, mass, vol):
        return _ops.p2g(x, v, C, stress, mass, vol, s.origin, s.dx, s.res, ORDER, DT, backend=backend)

    return Case(fn, _particle_inputs(s), [True] * 6)


@register("g2p")
def _g2p(s: Scene, backend: str) -> Case:
    with torch.no_grad():
        gm, gp = _ops.p2g(*_particle_inputs(s), s.origin, s.dx, s.res, ORDER, DT,
                          backend=_setup_backend(s.device))
        grid_v = _grid_velocity(gm, gp).contiguous()

    def fn(grid_v, x):
        return _ops.g2p(grid_v, x, s.origin, s.dx, ORDER, backend=backend)

    return Case(fn, [grid_v, s.x], [True, True])


@register("p2g_mass")
def _p2g_mass(s: Scene, backend: str) -> Case:
    def fn(x, mass):
        return _ops.p2g_mass(x, mass, s.origin, s.dx, s.res, ORDER, backend=backend)

    return Case(fn, [s.x, s.mass], [True, True])


@register("p2g+g2p")
def _p2g_g2p(s: Scene, backend: str) -> Case:
    """P2G, grid velocity mv / m (torch), G2P: the transfer round trip of a step, without the grid forces."""

    def fn(x, v, C, stress, mass, vol):
        gm, gp = _ops.p2g(x, v, C, stress, mass, vol, s.origin, s.dx, s.res, ORDER, DT, backend=backend)
        return _ops.g2p(_grid_velocity(gm, gp), x, s.origin, s.dx, ORDER, backend=backend)

    return Case(fn, _particle_inputs(s), [True] * 6)


@register("kirchhoff_stress", uses_grid=False)
def _kirchhoff_stress(s: Scene, backend: str) -> Case:
    def fn(F, mu, lam, material):
        return _ops.kirchhoff_stress(F, mu, lam, material, backend=backend)

    return Case(fn, [s.F, s.mu, s.lam, s.material], [True, True, True, False])


@register("substep")
def _substep(s: Scene, backend: str) -> Case:
    # Gravity, sticky floor, slip side walls and clamping: every branch of the fused substep runs.
    params = (s.origin, s.dx, s.res, ORDER, DT, [0.0, -9.8], 0.0, 1e-12, [1, 1, 2, 1], [3, 3, 3, 3], True)

    def fn(x, v, C, F, stress, mass, vol):
        return _ops.substep(x, v, C, F, stress, mass, vol, *params, backend=backend)

    return Case(fn, [s.x, s.v, s.C, s.F, s.stress, s.mass, s.vol], [True] * 7)


# "step": a whole Simulator step goes here once mpmtorch.Simulator exists, e.g.
#
#     @register("step")
#     def _step(s: Scene, backend: str) -> Case:
#         sim = Simulator(..., backend=backend)          # built from s.res, s.dx, s.dtype, s.device
#         return Case(lambda x, v, C, F: sim.step(State(x, v, C, F)).tensors().values(), [s.x, s.v, s.C, s.F],
#                     [True] * 4)


# ------------------------------------------------------------------------------------------------ timing


def _as_tuple(out) -> tuple[torch.Tensor, ...]:
    if isinstance(out, torch.Tensor):
        return (out,)
    return tuple(out)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


CLOCKS = {"wall": time.perf_counter, "cpu": time.thread_time}


def _time_ms(call: Callable[[], object], device: torch.device, repeats: int | None,
             clock: str = "wall") -> tuple[float, int]:
    """Median time in ms of `call` after one warm-up call, and the number of timed repeats.

    clock "wall": elapsed time (CUDA events on the GPU). "cpu": CPU time of the calling thread, which with one
    intra-op thread does all the work; on a shared machine it leaves out the time other processes held the core.
    """
    now = CLOCKS[clock] if device.type != "cuda" else time.perf_counter
    gc.collect()
    _sync(device)
    t0 = now()
    call()
    _sync(device)
    first = now() - t0
    if repeats is None:
        repeats = int(min(MAX_REPEATS, max(MIN_REPEATS, math.ceil(TIME_BUDGET_S / max(first, 1e-6)))))
        if repeats * first > SLOW_BUDGET_S:
            repeats = max(1, int(SLOW_BUDGET_S / first))
    times = []
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        for _ in range(repeats):
            if device.type == "cuda":
                start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                start.record()
                call()
                end.record()
                torch.cuda.synchronize(device)
                times.append(start.elapsed_time(end))
            else:
                t0 = now()
                call()
                times.append((now() - t0) * 1e3)
    finally:
        if gc_was_enabled:
            gc.enable()
    return statistics.median(times), repeats


def _held_bytes(fn, leaves) -> int:
    """Bytes of the tensors autograd saves for the backward plus the outputs (each storage once)."""
    with SavedBytes() as held:
        outs = _as_tuple(fn(*leaves))
    for o in outs:
        held.add(o)
    return held.nbytes


@dataclass
class Measurement:
    name: str
    backend: str
    n_particles: int
    grid: list[int] | None
    dtype: str
    threads: int
    device: str
    particles_per_cell: float | None
    forward_ms: float | None = None
    forward_backward_ms: float | None = None
    peak_mem_mb: float | None = None
    mem_kind: str = ""
    clock: str = "wall"
    repeats_forward: int = 0
    repeats_forward_backward: int = 0
    reference_over_compiled_forward: float | None = None
    reference_over_compiled_forward_backward: float | None = None
    error: str | None = None
    extra: dict = field(default_factory=dict)


def measure(bench: Benchmark, scene: Scene, backend: str, repeats: int | None, clock: str = "wall") -> Measurement:
    m = Measurement(
        name=bench.name, backend=backend, n_particles=scene.n, grid=list(scene.res) if bench.uses_grid else None,
        dtype=str(scene.dtype).replace("torch.", ""), threads=torch.get_num_threads(), device=str(scene.device),
        particles_per_cell=round(scene.particles_per_cell, 3) if bench.uses_grid else None,
        mem_kind="cuda_peak" if scene.device.type == "cuda" else "saved+outputs",
        clock="cuda_events" if scene.device.type == "cuda" else clock,
    )
    try:
        case = bench.setup(scene, backend)
        inputs = [t.detach() for t in case.inputs]
        leaves = [t.clone().requires_grad_(d) for t, d in zip(inputs, case.differentiable)]
        diff_leaves = [t for t, d in zip(leaves, case.differentiable) if d]
        with torch.no_grad():
            outs = _as_tuple(case.fn(*inputs))
        gen = torch.Generator().manual_seed(1)
        cots = [torch.randn(o.shape, generator=gen, dtype=torch.float64).to(o) for o in outs]

        def forward():
            with torch.no_grad():
                case.fn(*inputs)

        def forward_backward():
            o = _as_tuple(case.fn(*leaves))
            live = [(a, c) for a, c in zip(o, cots) if a.requires_grad]
            torch.autograd.grad([a for a, _ in live], diff_leaves, [c for _, c in live], allow_unused=True)

        m.forward_ms, m.repeats_forward = _time_ms(forward, scene.device, repeats, clock)
        m.forward_backward_ms, m.repeats_forward_backward = _time_ms(forward_backward, scene.device, repeats, clock)
        if scene.device.type == "cuda":
            torch.cuda.synchronize(scene.device)
            base = torch.cuda.memory_allocated(scene.device)
            torch.cuda.reset_peak_memory_stats(scene.device)
            forward_backward()
            torch.cuda.synchronize(scene.device)
            m.peak_mem_mb = (torch.cuda.max_memory_allocated(scene.device) - base) / 2**20
        else:
            m.peak_mem_mb = _held_bytes(case.fn, leaves) / 2**20
    except Exception as exc:  # a backend missing on this device must not end the sweep
        m.error = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    return m


# ------------------------------------------------------------------------------------------------ sweep and output


def _ratio(ref: float | None, comp: float | None) -> float | None:
    if ref is None or comp is None or comp <= 0:
        return None
    return ref / comp


def run(names: Sequence[str], ns: Sequence[int], grids: Sequence[int], dtype: torch.dtype, device: torch.device,
        repeats: int | None, on_result: Callable[[list[Measurement]], None], clock: str = "wall") -> list[Measurement]:
    """Times every (entry, N, grid) for both backends; calls on_result with each configuration's measurements."""
    results = []
    for name in names:
        bench = BENCHMARKS[name]
        for n in ns:
            for res in (grids if bench.uses_grid else grids[:1]):
                scene = make_scene(n, res, dtype, device)
                group = [measure(bench, scene, backend, repeats, clock) for backend in BACKENDS]
                by = {m.backend: m for m in group}
                if "compiled" in by and "reference" in by:
                    c, r = by["compiled"], by["reference"]
                    for m in group:
                        m.reference_over_compiled_forward = _ratio(r.forward_ms, c.forward_ms)
                        m.reference_over_compiled_forward_backward = _ratio(r.forward_backward_ms,
                                                                            c.forward_backward_ms)
                on_result(group)
                results.extend(group)
    return results


def _fmt(v: float | None, spec: str = "9.3f") -> str:
    return format(v, spec) if v is not None else format("-", ">" + spec.split(".")[0])


def _print_header(device, dtype, clock) -> None:
    print(f"mpmtorch-bench: torch {torch.__version__}, device {device}, dtype {str(dtype).replace('torch.', '')}, "
          f"threads {torch.get_num_threads()}, spline order {ORDER}, disk r={DISK_RADIUS} in [0,1]^2")
    if device.type == "cpu":
        print(f"times in ms (median, {clock} clock); ratio = reference / compiled; mem = MB saved for backward + "
              "outputs; ppc = particles per cell inside the disk")
    else:
        print("times in ms (median, CUDA events); ratio = reference / compiled; mem = MB CUDA peak over "
              "forward+backward; ppc = particles per cell inside the disk")
    print(f"{'op':<17}{'N':>8}{'grid':>6}{'ppc':>7} | {'fwd comp':>9}{'fwd ref':>10}{'ratio':>8} | "
          f"{'f+b comp':>9}{'f+b ref':>10}{'ratio':>8} | {'mem comp':>9}{'mem ref':>9}")


def _print_row(group: list[Measurement]) -> None:
    by = {m.backend: m for m in group}
    c, r = by.get("compiled"), by.get("reference")
    m0 = group[0]
    grid = str(m0.grid[0]) if m0.grid else "-"
    ppc = _fmt(m0.particles_per_cell, "7.1f")
    print(f"{m0.name:<17}{m0.n_particles:>8}{grid:>6}{ppc} | {_fmt(c.forward_ms)}{_fmt(r.forward_ms, '10.3f')}"
          f"{_fmt(c.reference_over_compiled_forward, '7.1f')}x | {_fmt(c.forward_backward_ms)}"
          f"{_fmt(r.forward_backward_ms, '10.3f')}{_fmt(c.reference_over_compiled_forward_backward, '7.1f')}x | "
          f"{_fmt(c.peak_mem_mb, '9.2f')}{_fmt(r.peak_mem_mb, '9.2f')}")
    for m in group:
        if m.error:
            print(f"    {m.backend}: {m.error}")
    sys.stdout.flush()


def _print_json(group: list[Measurement]) -> None:
    for m in group:
        d = {k: v for k, v in m.__dict__.items() if k != "extra"}
        d.update(m.extra)
        print(json.dumps(d))
    sys.stdout.flush()


def _parse_n(s: str) -> int:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--n: not a number: {s!r}") from None
    if not v >= 0 or v != int(v):
        raise argparse.ArgumentTypeError(f"--n: particle counts must be non-negative integers, got {s!r}")
    return int(v)


def _parse_grid(s: str) -> int:
    v = int(s.lower().split("x")[0]) if "x" in s.lower() else int(s)
    if v < 8:
        raise argparse.ArgumentTypeError(f"--grid: at least 8 nodes per axis, got {s!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mpmtorch-bench", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ops", nargs="+", default=None, metavar="OP",
                   help=f"entries to time (default: all): {', '.join(BENCHMARKS)}")
    p.add_argument("--n", nargs="+", type=_parse_n, default=list(DEFAULT_N), metavar="N",
                   help="particle counts (1e4 is accepted); default: 1000 10000 100000")
    p.add_argument("--grid", nargs="+", type=_parse_grid, default=list(DEFAULT_GRID), metavar="RES",
                   help="nodes per axis (square grids); default: 64 128 256")
    p.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's choice)")
    p.add_argument("--repeats", type=int, default=None,
                   help=f"timed repeats per measurement (default: adaptive, {MIN_REPEATS}..{MAX_REPEATS}, "
                        f"~{TIME_BUDGET_S} s each)")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    p.add_argument("--clock", choices=list(CLOCKS), default="wall",
                   help="CPU only: wall (default) or cpu (CPU time of the calling thread: steadier on a shared "
                        "machine; needs --threads 1)")
    p.add_argument("--json", action="store_true", help="one JSON object per line instead of the table")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    names = args.ops or list(BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        print(f"mpmtorch-bench: unknown --ops {unknown}; choose from {list(BENCHMARKS)}", file=sys.stderr)
        return 2
    if args.repeats is not None and args.repeats < 1:
        print("mpmtorch-bench: --repeats must be >= 1", file=sys.stderr)
        return 2
    if args.threads is not None:
        if args.threads < 1:
            print("mpmtorch-bench: --threads must be >= 1", file=sys.stderr)
            return 2
        torch.set_num_threads(args.threads)
    if args.clock == "cpu" and (args.threads != 1 or args.device != "cpu"):
        print("mpmtorch-bench: --clock cpu measures the calling thread only; use it with --threads 1 --device cpu",
              file=sys.stderr)
        return 2
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("mpmtorch-bench: --device cuda, but torch.cuda.is_available() is False", file=sys.stderr)
        return 2
    dtype = getattr(torch, args.dtype)
    t0 = time.perf_counter()
    if args.json:
        run(names, args.n, args.grid, dtype, device, args.repeats, _print_json, args.clock)
    else:
        _print_header(device, dtype, args.clock)
        run(names, args.n, args.grid, dtype, device, args.repeats, _print_row, args.clock)
        print(f"total {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
