"""Batched-scene benchmark: B small scenes in one call (mpmtorch.BatchedScenes) against a Python loop over them.

The scene is the step benchmark's disk (mpmtorch.bench.scenes.disk_particles) on the report's 32-cell grid (~290
particles, fixed-corotated, gravity, slip walls 3 nodes thick, dt = the CFL step of the stiffest scene), one per
batch entry with its own Young's modulus (E0 (1 + b / B)) and a small per-scene initial velocity, so the scenes
differ. Each B times a T-step rollout of all B scenes:

  loop      for each scene: sim.rollout(scene, T)  (forward under no_grad; forward + backward: the backward of
            each scene's loss after its rollout)
  batched   BatchedScenes(sim).rollout(scenes, T)  (one stress and one substep call per step for all B scenes; the
            backward of the summed loss)

Rows (``python -m mpmtorch.bench.batched --json``: one JSON object per line, otherwise a table), name
"batched_scenes": B, grid, n_particles (per scene), steps, dtype, threads, forward_loop_ms,
forward_batched_ms, forward_speedup (loop / batched), forward_backward_loop_ms, forward_backward_batched_ms,
forward_backward_speedup (wall time), the same four times as process CPU time (``*_cpu_ms``, steadier on a shared
machine) and their speedups (``*_cpu_speedup``), goal_speedup (B / 2, the issue's goal), per_scene_step_us_loop /
per_scene_step_us_batched (forward CPU time per scene-step: a loop pays the per-step overhead once per scene, a
batch once per step). Times are the median of ``repeats`` whole runs (ms); the loss is sum(w x_T) + sum(w_F F_T)
with fixed random weights.
"""

from __future__ import annotations

import argparse
from typing import Optional, Sequence

import torch

from ..physics.batched import BatchedScenes
from ..physics.grid import Walls
from ..physics.materials import FixedCorotated
from ..physics.particles import Particles
from ..physics.simulator import Simulator
from .meters import median_ms, print_rows
from .step import _loss_weights
from .scenes import DISK_RADIUS, disk_particles

DEFAULT_BATCHES = (1, 4, 16, 64, 256)


def scenes_for(B: int, n_cells: int, dtype: torch.dtype,
               radius: float = DISK_RADIUS) -> tuple[Simulator, list[Particles]]:
    """The simulator and B distinct disks (see the module docstring)."""
    grid, body = disk_particles(n_cells, radius=radius, dtype=dtype)
    scenes = []
    gen = torch.Generator().manual_seed(0)
    for b in range(B):
        v = 0.2 * torch.randn(1, 2, generator=gen, dtype=torch.float64).to(dtype).expand(body.n, 2).contiguous()
        scenes.append(Particles(x=body.x, mass=body.mass, vol=body.vol, E=body.E * (1 + b / B), nu=body.nu,
                                material=body.material, v=v))
    stiffest = Particles(x=body.x, mass=body.mass, vol=body.vol, E=body.E * 2, nu=body.nu, material=body.material)
    dt = Simulator(grid).stable_dt(stiffest)
    sim = Simulator(grid, [FixedCorotated()], dt=dt, gravity=(0.0, -9.8), walls=Walls.all("slip", 3),
                    mass_threshold=1e-9 * float(body.mass.mean()), dt_policy="ignore")
    return sim, scenes


def _leaf(p: Particles) -> Particles:
    return Particles(x=p.x.detach().clone().requires_grad_(), mass=p.mass, vol=p.vol, E=p.E, nu=p.nu,
                     material=p.material, v=p.v)


def batched_rows(batches: Sequence[int] = DEFAULT_BATCHES, n_cells: int = 32, steps: int = 50, repeats: int = 3,
                 dtype: torch.dtype = torch.float32, threads: Optional[int] = None,
                 radius: float = DISK_RADIUS) -> list[dict]:
    old_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    rows = []
    try:
        for B in batches:
            sim, scenes = scenes_for(int(B), n_cells, dtype, radius)
            batch = BatchedScenes(sim)
            wx, wF = _loss_weights(scenes[0])

            def loop_forward():
                with torch.no_grad():
                    for p in scenes:
                        sim.rollout(p, steps)

            def batched_forward():
                with torch.no_grad():
                    batch.rollout(scenes, steps)

            def loop_forward_backward():
                for p in scenes:
                    f = sim.rollout(_leaf(p), steps).final
                    ((wx * f.x).sum() + (wF * f.F).sum()).backward()

            def batched_forward_backward():
                finals = batch(scenes_leaf := [_leaf(p) for p in scenes], steps)
                sum((wx * f.x).sum() + (wF * f.F).sum() for f in finals).backward()
                return scenes_leaf

            for fn in (loop_forward, batched_forward):  # warm-up (scratch grids, autograd, first-call costs)
                fn()
            fl, fl_cpu = median_ms(loop_forward, repeats)
            fbat, fbat_cpu = median_ms(batched_forward, repeats)
            bl, bl_cpu = median_ms(loop_forward_backward, repeats)
            bbat, bbat_cpu = median_ms(batched_forward_backward, repeats)
            rows.append({"name": "batched_scenes", "B": int(B), "grid": n_cells, "radius": radius,
                         "n_particles": scenes[0].n,
                         "steps": steps, "dtype": str(dtype).replace("torch.", ""),
                         "threads": torch.get_num_threads(), "repeats": repeats,
                         "forward_loop_ms": fl, "forward_batched_ms": fbat, "forward_speedup": fl / fbat,
                         "forward_backward_loop_ms": bl, "forward_backward_batched_ms": bbat,
                         "forward_backward_speedup": bl / bbat,
                         "forward_cpu_speedup": fl_cpu / fbat_cpu, "forward_backward_cpu_speedup": bl_cpu / bbat_cpu,
                         "forward_loop_cpu_ms": fl_cpu, "forward_batched_cpu_ms": fbat_cpu,
                         "forward_backward_loop_cpu_ms": bl_cpu, "forward_backward_batched_cpu_ms": bbat_cpu,
                         "goal_speedup": B / 2, "per_scene_step_us_batched": 1e3 * fbat_cpu / (B * steps),
                         "per_scene_step_us_loop": 1e3 * fl_cpu / (B * steps)})
    finally:
        torch.set_num_threads(old_threads)
    return rows


def format_table(rows: list[dict]) -> str:
    head = (f"{'B':>4} {'fwd loop ms':>12} {'fwd batched':>12} {'speedup':>8} {'(cpu)':>7} {'f+b loop ms':>12} "
            f"{'f+b batched':>12} {'speedup':>8} {'(cpu)':>7} {'goal B/2':>8} {'us/scene-step loop/batched':>27}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['B']:>4} {r['forward_loop_ms']:>12.1f} {r['forward_batched_ms']:>12.1f} "
                     f"{r['forward_speedup']:>7.2f}x {r['forward_cpu_speedup']:>6.2f}x "
                     f"{r['forward_backward_loop_ms']:>12.1f} {r['forward_backward_batched_ms']:>12.1f} "
                     f"{r['forward_backward_speedup']:>7.2f}x {r['forward_backward_cpu_speedup']:>6.2f}x "
                     f"{r['goal_speedup']:>8g} {r['per_scene_step_us_loop']:>13.1f} / "
                     f"{r['per_scene_step_us_batched']:<11.1f}")
    if rows:
        r = rows[0]
        lines.append(f"grid {r['grid']}, {r['n_particles']} particles per scene, {r['steps']} steps, {r['dtype']}, "
                     f"{r['threads']} threads, median of {r['repeats']}")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> None:
    ap = argparse.ArgumentParser(description="B small scenes in one call (BatchedScenes) against a Python loop.")
    ap.add_argument("--batches", type=int, nargs="+", default=list(DEFAULT_BATCHES))
    ap.add_argument("--grid", type=int, default=32, help="cells per axis of each scene")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    ap.add_argument("--radius", type=float, default=DISK_RADIUS, help="disk radius (world units, grid [0, 1]^2)")
    ap.add_argument("--json", action="store_true", help="one JSON object per row")
    args = ap.parse_args(argv)
    dtype = {"float32": torch.float32, "float64": torch.float64}[args.dtype]
    rows = batched_rows(args.batches, args.grid, args.steps, args.repeats, dtype, args.threads, args.radius)
    print_rows(rows, args.json, format_table)


if __name__ == "__main__":
    main()
