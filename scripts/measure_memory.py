"""Bytes stored for backward per particle-step of a rollout with gradients.

    python scripts/measure_memory.py [--steps 100] [--grid 64] [--threads 1]

The scene is the step benchmark's elastic disk (mpmtorch.bench.scenes.disk_particles: radius 0.15, 4 particles per cell, ~1.2k
particles on a 64-cell grid, gravity, slip walls, dt = stable_dt). "stored" is the sum of the unique storages
(deduplicated by data_ptr) of every tensor autograd saves during the forward rollout, captured with
torch.autograd.graph.saved_tensors_hooks. With checkpoint_every = K, the forward stores only each segment's input
state; the backward then recomputes one segment at a time, which holds K steps of the plain per-step storage on top
("peak in backward" below is that sum: stored + K x plain bytes per step). The expected plain figure is 12 numbers
per particle-step in 2D (x 2, v 2, C 4, F 4; the stress is evaluated inside the substep op and recomputed in its
backward): 48 B in float32, 96 B in float64 (16 numbers, 64 B and 128 B, with Simulator.fuse_stress = False, where
the stress op's output is saved too).
"""

from __future__ import annotations

import argparse

import torch

from mpmtorch import FixedCorotated, Simulator
from mpmtorch.bench.meters import SavedBytes
from mpmtorch.bench.scenes import disk_particles


def measure(n_cells: int, steps: int, dtype: torch.dtype, checkpoint_every: int) -> dict:
    grid, body = disk_particles(n_cells, dtype=dtype)
    body.x = body.x.clone().requires_grad_()
    sim = Simulator(grid, [FixedCorotated()], dt=Simulator(grid).stable_dt(body), gravity=(0.0, -9.8))
    with SavedBytes() as saved:
        final = sim.rollout(body, steps, checkpoint_every=checkpoint_every).final
    final.x.sum().backward()  # the graph is complete and differentiable
    return {"dtype": str(dtype).replace("torch.", ""), "checkpoint_every": checkpoint_every, "n": body.n,
            "steps": steps, "stored_bytes": saved.nbytes, "per_particle_step": saved.nbytes / (body.n * steps)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--grid", type=int, default=64)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"saved-for-backward bytes, {args.grid}-cell grid, T = {args.steps} steps, "
          f"threads {torch.get_num_threads()}")
    head = (f"{'dtype':<8} {'ckpt K':>6} {'particles':>9} {'stored MB':>10} {'B/particle-step':>16} "
            f"{'peak in backward B/particle-step':>33}")
    print(head)
    print("-" * len(head))
    for dtype in (torch.float32, torch.float64):
        plain = None
        for k in (0, 10, 50):
            r = measure(args.grid, args.steps, dtype, k)
            if k == 0:
                plain = r["per_particle_step"]
            peak = r["per_particle_step"] + (k * plain / args.steps if k else 0.0)
            print(f"{r['dtype']:<8} {k:>6} {r['n']:>9} {r['stored_bytes'] / 1e6:>10.3f} "
                  f"{r['per_particle_step']:>16.2f} {peak:>33.2f}")


if __name__ == "__main__":
    main()
