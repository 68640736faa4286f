"""Module benchmark: the host reads of a rollout step, and torch.compile of a step.

A host read is a value a step brings from a tensor into Python (``Tensor.__bool__``, ``__int__``, ``__float__``,
``__index__``, ``__format__``, ``item``, ``tolist``, ``nonzero`` (its size)): on a GPU each one waits for the device
(a sync), and under torch.compile each one breaks the graph. :class:`HostReads` counts them by source line.

Rows (``python -m mpmtorch.bench.module --json``: one JSON object per row, otherwise a table):
  name="host_reads"   backend, check_every, reads_per_step: the host reads one step adds to a rollout (the reads
                      of a 2T-step rollout minus those of a T-step one, / T), and where: "file:line" -> count per step
  name="compile_step" a step of the step benchmark's disk (mpmtorch.bench.scenes) with the reference backend (or
                      ``--sim-backends compiled``), eager vs ``torch.compile`` (inductor; both backends' steps trace
                      as one graph: the reference twin's checks are assert ops while tracing): compile_s (the first
                      call),
                      eager_ms / compiled_ms per step, forward (no_grad) and forward + backward, speedup = eager /
                      compiled, graphs and graph_breaks (torch._dynamo.explain), break_at: the source lines where the
                      graph breaks, fullgraph: whether ``fullgraph=True`` traces, and if not, why (its first line)
"""

from __future__ import annotations

import argparse
import os
import time
import traceback
from collections import Counter
from typing import Optional, Sequence

import torch
from torch.overrides import TorchFunctionMode

from ..physics.materials import FixedCorotated
from ..physics.particles import Particles, State
from ..physics.simulator import Simulator
from .meters import print_rows
from .scenes import disk_particles

READS = {"__bool__", "__int__", "__float__", "__index__", "__format__", "item", "tolist", "nonzero"}
_PACKAGE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class HostReads(TorchFunctionMode):
    """Counts the host reads made while active, by the innermost mpmtorch source line that made them."""

    def __init__(self):
        super().__init__()
        self.where: Counter = Counter()

    @property
    def count(self) -> int:
        return sum(self.where.values())

    def __torch_function__(self, func, types, args=(), kwargs=None):
        if getattr(func, "__name__", "") in READS:
            self.where[_caller()] += 1
        return func(*args, **(kwargs or {}))


def _caller() -> str:
    for frame in reversed(traceback.extract_stack()[:-2]):
        path = os.path.abspath(frame.filename)
        if path.startswith(_PACKAGE) and not path.endswith(os.path.join("bench", "module.py")):
            return f"{os.path.relpath(path, os.path.dirname(_PACKAGE))}:{frame.lineno}"
    return "outside mpmtorch"


def host_reads_per_step(sim: Simulator, particles: Particles, steps: int = 4, controls=None,
                        grad: bool = False) -> Counter:
    """Host reads per step of ``sim.rollout(particles, ...)``: those of a 2T-step rollout minus a T-step one, / T,
    by source line (a Counter of floats)."""
    def run(t):
        with torch.set_grad_enabled(grad), HostReads() as reads:
            sim.rollout(particles, t, controls=controls)
        return reads.where
    short, long = run(steps), run(2 * steps)
    return Counter({k: (long[k] - short.get(k, 0)) / steps for k in long if long[k] != short.get(k, 0)})


def _scene(n_cells: int, dtype: torch.dtype, backend: str, check_every: int):
    grid, body = disk_particles(n_cells, dtype=dtype)
    sim = Simulator(grid, [FixedCorotated()], dt=Simulator(grid).stable_dt(body), gravity=(0.0, -9.8),
                    backend=backend, check_every=check_every)
    return sim, body


def host_read_rows(n_cells: int = 16, dtype: torch.dtype = torch.float64) -> list[dict]:
    rows = []
    for backend in ("compiled", "reference"):
        for check_every in (1, 0):
            sim, body = _scene(n_cells, dtype, backend, check_every)
            where = host_reads_per_step(sim, body)
            rows.append({"name": "host_reads", "backend": backend, "check_every": check_every, "grid": n_cells,
                         "reads_per_step": sum(where.values()), "where": dict(sorted(where.items()))})
    return rows


def step_function(sim: Simulator, body):
    """``step(x, v, C, F) -> (x, v, C, F, flags)``: one step of ``sim`` on the prepared ``body`` and its check
    flags (:meth:`Simulator.check_flags`, unread), as a function of tensors (what torch.compile is given)."""
    def step(x, v, C, F):
        new = sim.step(State(x, v, C, F), body)
        flags = sim.check_flags(new, body)
        return new.x, new.v, new.C, new.F, flags
    return step


def _time_steps(step, state: State, steps: int, grad: bool, repeats: int) -> float:
    """Median ms per step of ``steps`` steps (and, with grad, the backward of sum(x_T))."""
    times = []
    for _ in range(repeats):
        x = state.x.detach().clone().requires_grad_(grad)
        s = (x, state.v, state.C, state.F)
        t0 = time.perf_counter()
        with torch.set_grad_enabled(grad):
            for _ in range(steps):
                s = step(*s)[:4]
            if grad:
                s[0].sum().backward()
        times.append(time.perf_counter() - t0)
    return 1e3 * sorted(times)[len(times) // 2] / steps


def compile_rows(n_cells: int = 32, steps: int = 50, repeats: int = 3, dtype: torch.dtype = torch.float32,
                 backend: str = "inductor", sim_backend: str = "reference") -> list[dict]:
    """Eager vs torch.compile(backend) of a step of the ``sim_backend`` simulator (check_every=0: no host read of
    the simulator layer's own in the step); see the module docstring."""
    import torch._dynamo

    sim, particles = _scene(n_cells, dtype, sim_backend, 0)
    body, state = sim.prepare(particles), sim.initial_state(particles)
    eager = step_function(sim, body)
    torch._dynamo.reset()
    explained = torch._dynamo.explain(eager)(state.x, state.v, state.C, state.F)
    torch._dynamo.reset()
    try:
        torch.compile(eager, fullgraph=True, backend="eager")(state.x, state.v, state.C, state.F)
        fullgraph = "yes"
    except Exception as exc:  # noqa: BLE001  (any tracing failure is the answer)
        fullgraph = f"no: {str(exc).strip().splitlines()[0][:160]}"
    torch._dynamo.reset()
    compiled = torch.compile(eager, backend=backend)
    t0 = time.perf_counter()
    compiled(state.x, state.v, state.C, state.F)
    x = state.x.detach().clone().requires_grad_()
    compiled(x, state.v, state.C, state.F)[0].sum().backward()
    compile_s = time.perf_counter() - t0
    row = {"name": "compile_step", "backend": sim_backend, "compile_backend": backend, "grid": n_cells,
           "n_particles": particles.n, "dtype": str(dtype).replace("torch.", ""), "threads": torch.get_num_threads(),
           "steps": steps, "compile_s": compile_s, "graphs": explained.graph_count,
           "graph_breaks": explained.graph_break_count,
           "break_at": sorted({_frame(r) for r in explained.break_reasons}), "fullgraph": fullgraph}
    for grad, key in ((False, "forward"), (True, "forward_backward")):
        e = _time_steps(eager, state, steps, grad, repeats)
        c = _time_steps(compiled, state, steps, grad, repeats)
        row.update({f"{key}_eager_ms": e, f"{key}_compiled_ms": c, f"{key}_speedup": e / c})
    torch._dynamo.reset()
    return [row]


def _frame(reason) -> str:
    """'file:line' (relative to the repository) of the innermost user frame of a graph break."""
    if not reason.user_stack:
        return "?"
    f = reason.user_stack[-1]
    path = os.path.abspath(f.filename)
    if path.startswith(_PACKAGE):
        path = os.path.relpath(path, os.path.dirname(_PACKAGE))
    return f"{path}:{f.lineno}"


def format_table(rows: list[dict]) -> str:
    lines = []
    for r in rows:
        if r["name"] == "host_reads":
            where = ", ".join(f"{k} x{v:g}" for k, v in r["where"].items()) or "-"
            lines.append(f"host reads / step  {r['backend']:<9} check_every={r['check_every']}: "
                         f"{r['reads_per_step']:g}  ({where})")
        else:
            lines.append(f"compile step  {r['backend']} grid {r['grid']} ({r['n_particles']} particles, {r['dtype']}, "
                         f"{r['threads']} thr): compile {r['compile_s']:.1f} s, {r['graphs']} graphs / "
                         f"{r['graph_breaks']} breaks (at {', '.join(r['break_at'])}), fullgraph {r['fullgraph']}")
            for key in ("forward", "forward_backward"):
                lines.append(f"    {key:<16} eager {r[f'{key}_eager_ms']:.3f} ms/step, compiled "
                             f"{r[f'{key}_compiled_ms']:.3f} ms/step, speedup {r[f'{key}_speedup']:.2f}x")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> None:
    ap = argparse.ArgumentParser(description="Host reads per rollout step, and torch.compile of a reference step.")
    ap.add_argument("--grid", type=int, default=32, help="cells per axis of the compile scene")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    ap.add_argument("--compile-backend", default="inductor")
    ap.add_argument("--sim-backends", nargs="+", default=["reference"], choices=["compiled", "reference"],
                    help="the simulator backends whose step is compiled")
    ap.add_argument("--no-compile", action="store_true", help="only the host-read rows")
    ap.add_argument("--json", action="store_true", help="one JSON object per row")
    args = ap.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    dtype = {"float32": torch.float32, "float64": torch.float64}[args.dtype]
    rows = host_read_rows()
    if not args.no_compile:
        for sim_backend in args.sim_backends:
            rows += compile_rows(args.grid, args.steps, args.repeats, dtype, args.compile_backend, sim_backend)
    print_rows(rows, args.json, format_table)


if __name__ == "__main__":
    main()
