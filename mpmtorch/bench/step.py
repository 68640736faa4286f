"""Step benchmark: a whole rollout of an elastic disk, forward (no_grad) and forward + backward, per backend.

The scene (mpmtorch.bench.scenes.disk_particles): a disk of radius 0.15 in the unit square, sampled on a lattice of
spacing dx / 2 (4 particles per cell: ~1.2k particles on a 64-cell grid, ~4.6k on 128), fixed-corotated with E = 1e3, nu = 0.3, density 1, gravity
(0, -9.8), slip walls 3 nodes thick, dt = Simulator.stable_dt (CFL 0.5). The loss of the backward pass is
sum(w * x_T) + sum(w_F * F_T) with fixed random weights.

Every row reports
  forward_ms, forward_backward_ms              per step (median over repeats of a whole T-step rollout, / T)
  forward_total_ms, forward_backward_total_ms  the whole rollout (median over repeats)
  forward_cpu_ms, forward_backward_cpu_ms      per step, process CPU time (all threads summed); with threads = 1 it
                                               is the wall time without the waits a busy shared machine adds
  peak_mem_mb   bytes autograd keeps for backward during the T-step rollout with gradients / 1e6: the unique
                storages of every saved tensor (torch.autograd.graph.saved_tensors_hooks, deduplicated by data_ptr).
                It is the memory that grows with T; the transient per-step scratch (grids) is not included.

``python -m mpmtorch.bench.step --grids 128 --threads 1`` prints a table with the reference / compiled ratio;
``--json`` prints one JSON object per row instead. ``--small`` times the small scene instead: a disk of radius
SMALL_RADIUS (2 cells of the 64-cell grid: ~50 particles there), whose time per step is the fixed per-step cost of
the step path (per-call work, grid passes, Python and autograd), rows named "step-small". ``--step-by-step`` runs
every step as its own op (Simulator.batch_steps = False) instead of a rollout's stretches of steps as one op: the
rows then say batch_steps false.
"""

from __future__ import annotations

import argparse
from typing import Optional, Sequence

import torch

from ..physics.materials import FixedCorotated
from ..physics.particles import Particles
from ..physics.simulator import Simulator
from ..ops.extension import cpu_kernel_level
from .meters import SavedBytes, median_ms, print_rows
from .scenes import disk_particles

WARMUP_STEPS = 3
SMALL_RADIUS = 2.0 / 64  # the --small scene: ~50 particles on a 64-cell grid


def _loss_weights(body: Particles) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    D = body.x.shape[1]
    wx = torch.randn(body.n, D, generator=gen, dtype=torch.float64).to(body.dtype)
    wF = torch.randn(body.n, D, D, generator=gen, dtype=torch.float64).to(body.dtype)
    return wx, wF


def _forward(sim: Simulator, body: Particles, steps: int) -> None:
    with torch.no_grad():
        sim.rollout(body, steps)


def _forward_backward(sim: Simulator, body: Particles, steps: int, weights, saved: Optional[SavedBytes] = None):
    x = body.x.detach().clone().requires_grad_()
    p = Particles(x=x, mass=body.mass, vol=body.vol, E=body.E, nu=body.nu, material=body.material)
    wx, wF = weights
    if saved is not None:
        with saved:
            final = sim.rollout(p, steps).final
    else:
        final = sim.rollout(p, steps).final
    ((wx * final.x).sum() + (wF * final.F).sum()).backward()
    return x.grad


def step_benchmark(grids: Sequence[int] = (64, 128), steps: int = 200, threads: Optional[int] = None,
                   repeats: int = 3, dtype: torch.dtype = torch.float32,
                   backends: Sequence[str] = ("compiled", "reference"), small: bool = False,
                   batch_steps: bool = True) -> list[dict]:
    """Time a T-step rollout of the elastic disk on each grid and backend; see the module docstring for the scene
    and the meaning of every key. ``threads`` sets torch.set_num_threads for the run (restored after); ``small``
    times the disk of radius SMALL_RADIUS instead (rows named "step-small"); ``batch_steps`` False runs every step as
    its own op (Simulator.batch_steps)."""
    if steps < 1 or repeats < 1:
        raise ValueError(f"step_benchmark: steps and repeats must be >= 1, got {steps}, {repeats}")
    if isinstance(dtype, str):
        dtype = {"float32": torch.float32, "float64": torch.float64}[dtype]
    old_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    rows = []
    try:
        for n_cells in grids:
            if small:
                grid, body = disk_particles(int(n_cells), radius=SMALL_RADIUS, dtype=dtype)
            else:
                grid, body = disk_particles(int(n_cells), dtype=dtype)
            dt = Simulator(grid).stable_dt(body)
            weights = _loss_weights(body)
            for backend in backends:
                sim = Simulator(grid, [FixedCorotated()], dt=dt, gravity=(0.0, -9.8), backend=backend)
                sim.batch_steps = batch_steps
                _forward(sim, body, WARMUP_STEPS)
                _forward_backward(sim, body, WARMUP_STEPS, weights)
                fwd, fwd_cpu = median_ms(lambda: _forward(sim, body, steps), repeats)
                fb, fb_cpu = median_ms(lambda: _forward_backward(sim, body, steps, weights), repeats)
                saved = SavedBytes()
                _forward_backward(sim, body, steps, weights, saved)
                rows.append({
                    "name": "step-small" if small else "step", "backend": backend, "n_particles": body.n, "grid": int(n_cells),
                    "dtype": str(dtype).replace("torch.", ""), "threads": torch.get_num_threads(), "steps": steps,
                    "forward_ms": fwd / steps, "forward_backward_ms": fb / steps,
                    "forward_total_ms": fwd, "forward_backward_total_ms": fb,
                    "forward_cpu_ms": fwd_cpu / steps, "forward_backward_cpu_ms": fb_cpu / steps,
                    "peak_mem_mb": saved.nbytes / 1e6, "repeats": repeats, "cpu_kernels": cpu_kernel_level(),
                    "batch_steps": batch_steps,
                })
    finally:
        torch.set_num_threads(old_threads)
    return rows


def format_table(rows: list[dict]) -> str:
    """Rows as a text table, with the reference / compiled time ratio for each grid."""
    head = (f"{'backend':<10} {'grid':>5} {'particles':>9} {'dtype':>8} {'thr':>3} {'steps':>5} "
            f"{'fwd ms/step':>11} {'f+b ms/step':>11} {'fwd total ms':>12} {'f+b total ms':>12} "
            f"{'cpu fwd/step':>12} {'cpu f+b/step':>12} {'saved MB':>9}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['backend']:<10} {r['grid']:>5} {r['n_particles']:>9} {r['dtype']:>8} {r['threads']:>3} "
                     f"{r['steps']:>5} {r['forward_ms']:>11.3f} {r['forward_backward_ms']:>11.3f} "
                     f"{r['forward_total_ms']:>12.1f} {r['forward_backward_total_ms']:>12.1f} "
                     f"{r['forward_cpu_ms']:>12.3f} {r['forward_backward_cpu_ms']:>12.3f} "
                     f"{r['peak_mem_mb']:>9.2f}")
    by_key = {}
    for r in rows:
        by_key.setdefault((r["grid"], r["dtype"]), {})[r["backend"]] = r
    ratios = []
    for (grid, dt), d in by_key.items():
        if "compiled" in d and "reference" in d:
            c, ref = d["compiled"], d["reference"]
            ratios.append(f"grid {grid} {dt}: reference / compiled = {ref['forward_ms'] / c['forward_ms']:.1f}x "
                          f"forward, {ref['forward_backward_ms'] / c['forward_backward_ms']:.1f}x forward+backward "
                          f"(wall); CPU time {ref['forward_cpu_ms'] / c['forward_cpu_ms']:.1f}x, "
                          f"{ref['forward_backward_cpu_ms'] / c['forward_backward_cpu_ms']:.1f}x")
    return "\n".join(lines + ([""] + ratios if ratios else []))


def main(argv: Optional[Sequence[str]] = None) -> None:
    ap = argparse.ArgumentParser(description="Time T-step MLS-MPM rollouts (forward, forward+backward) of an "
                                             "elastic disk, compiled vs reference backend.")
    ap.add_argument("--grids", type=int, nargs="+", default=[64, 128], help="cells per axis")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    ap.add_argument("--backends", nargs="+", default=["compiled", "reference"], choices=["compiled", "reference"])
    ap.add_argument("--small", action="store_true",
                    help=f"the small scene (disk radius {SMALL_RADIUS:g}: ~50 particles on a 64-cell grid)")
    ap.add_argument("--step-by-step", action="store_true",
                    help="every step as its own op (Simulator.batch_steps = False), not stretches of steps as one op")
    ap.add_argument("--json", action="store_true", help="one JSON object per row")
    args = ap.parse_args(argv)
    rows = step_benchmark(grids=args.grids, steps=args.steps, threads=args.threads, repeats=args.repeats,
                          dtype=args.dtype, backends=args.backends, small=args.small,
                          batch_steps=not args.step_by_step)
    print_rows(rows, args.json, format_table)


if __name__ == "__main__":
    main()
