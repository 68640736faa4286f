"""3D step benchmark: a whole rollout of an elastic ball, forward (no_grad) and forward + backward.

The scene: a ball in the unit cube, ``particles`` positions uniform at random inside it (seed 0), radius chosen so
the ball holds about 4 particles per cell, fixed-corotated with E = 1e3, nu = 0.3, density 1, gravity (0, -9.8, 0),
slip walls 3 nodes thick on all six faces, dt = Simulator.stable_dt (CFL 0.5). The loss of the backward pass is
sum(w * x_T) + sum(w_F * F_T) with fixed random weights.

Every row reports forward_ms and forward_backward_ms per step (median over repeats of a whole T-step rollout, / T),
their process CPU time per step, and bytes_per_particle_step: the unique storages autograd keeps for backward
during the rollout with gradients (mpmtorch.bench.meters.SavedBytes) / (N T).

``python -m mpmtorch.bench.step3d --sizes 32:10000 64:100000 --steps 5 --threads 1 --json``
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Optional, Sequence

import torch

from ..physics.grid import Grid, Walls
from ..physics.materials import FixedCorotated
from ..physics.particles import Particles
from ..physics.simulator import Simulator
from .meters import SavedBytes, median_ms
from .step import WARMUP_STEPS, _forward, _forward_backward, _loss_weights  # the 2D benchmark's, D-generic

PARTICLES_PER_CELL = 4


def ball_scene(n_cells: int, n_particles: int, dtype: torch.dtype = torch.float32) -> tuple[Grid, Particles]:
    """The benchmark ball: N positions [N, 3] uniform in a ball at (0.5, 0.5, 0.5) of about N / 4 cells' volume."""
    grid = Grid.cube(n_cells)
    volume = n_particles / PARTICLES_PER_CELL * grid.dx ** 3
    radius = min((3.0 * volume / (4.0 * math.pi)) ** (1.0 / 3.0), 0.35)
    gen = torch.Generator().manual_seed(0)
    d = torch.randn(n_particles, 3, generator=gen, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    r = radius * torch.rand(n_particles, 1, generator=gen, dtype=torch.float64) ** (1.0 / 3.0)
    x = (0.5 + r * d).to(dtype)
    vol = 4.0 / 3.0 * math.pi * radius ** 3 / n_particles
    return grid, Particles.uniform(x.contiguous(), 1.0, vol, 1e3, 0.3)


def step3d_benchmark(sizes: Sequence[tuple[int, int]] = ((32, 10_000), (64, 100_000)), steps: int = 5,
                     threads: Optional[int] = None, repeats: int = 1, dtype: torch.dtype = torch.float32,
                     backends: Sequence[str] = ("compiled",)) -> list[dict]:
    """Time a T-step rollout of the ball for each (cells per axis, particles) and backend."""
    if steps < 1 or repeats < 1:
        raise ValueError(f"step3d_benchmark: steps and repeats must be >= 1, got {steps}, {repeats}")
    if isinstance(dtype, str):
        dtype = {"float32": torch.float32, "float64": torch.float64}[dtype]
    old_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    rows = []
    try:
        for n_cells, n_particles in sizes:
            grid, body = ball_scene(int(n_cells), int(n_particles), dtype)
            dt = Simulator(grid, gravity=(0.0, 0.0, 0.0)).stable_dt(body)
            weights = _loss_weights(body)
            for backend in backends:
                sim = Simulator(grid, [FixedCorotated()], dt=dt, gravity=(0.0, -9.8, 0.0),
                                walls=Walls.all("slip", 3), backend=backend)
                _forward(sim, body, min(WARMUP_STEPS, steps))
                fwd, fwd_cpu = median_ms(lambda: _forward(sim, body, steps), repeats)
                fb, fb_cpu = median_ms(lambda: _forward_backward(sim, body, steps, weights), repeats)
                saved = SavedBytes()
                _forward_backward(sim, body, steps, weights, saved)
                rows.append({
                    "name": "step3d", "backend": backend, "n_particles": body.n, "grid": int(n_cells),
                    "dtype": str(dtype).replace("torch.", ""), "threads": torch.get_num_threads(), "steps": steps,
                    "forward_ms": fwd / steps, "forward_backward_ms": fb / steps,
                    "forward_cpu_ms": fwd_cpu / steps, "forward_backward_cpu_ms": fb_cpu / steps,
                    "bytes_per_particle_step": saved.nbytes / (body.n * steps), "repeats": repeats,
                })
    finally:
        torch.set_num_threads(old_threads)
    return rows


def _size(text: str) -> tuple[int, int]:
    cells, _, n = text.partition(":")
    if not n:
        raise argparse.ArgumentTypeError(f"a size is CELLS:PARTICLES, e.g. 32:10000, got {text!r}")
    return int(cells), int(n)


def main(argv: Optional[Sequence[str]] = None) -> None:
    ap = argparse.ArgumentParser(description="Time T-step 3D MLS-MPM rollouts (forward, forward+backward) of an "
                                             "elastic ball.")
    ap.add_argument("--sizes", type=_size, nargs="+", default=[(32, 10_000), (64, 100_000)],
                    help="CELLS:PARTICLES, cells per axis and particle count")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    ap.add_argument("--backends", nargs="+", default=["compiled"], choices=["compiled", "reference"])
    ap.add_argument("--json", action="store_true", help="one JSON object per row")
    args = ap.parse_args(argv)
    rows = step3d_benchmark(args.sizes, args.steps, args.threads, args.repeats, args.dtype, args.backends)
    for r in rows:
        if args.json:
            print(json.dumps(r))
        else:
            print(f"{r['backend']:<9} grid {r['grid']:>3}^3 N {r['n_particles']:>7} {r['dtype']} thr {r['threads']}: "
                  f"fwd {r['forward_ms']:.2f} ms/step, f+b {r['forward_backward_ms']:.2f} ms/step, "
                  f"{r['bytes_per_particle_step']:.0f} B/particle-step")


if __name__ == "__main__":
    main()
