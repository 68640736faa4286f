"""What each simulator feature costs in memory and time, and that a feature a scene does not use costs nothing.

    python scripts/measure_features.py [--steps 100] [--grid 64] [--repeats 5] [--threads 1] [--dtype float32]

The scene is the step benchmark's elastic disk (mpmtorch.bench.scenes.disk_particles: radius 0.15, 4 particles per cell, ~1.2k
particles on a 64-cell grid, dt = stable_dt). Configurations:

  plain            fixed-corotated, no gravity, no drag, no controls, no plasticity, no checkpointing
  declared-unused  plain, with a Snow and a TorchStress material in the list that no particle uses, gravity (0, 0),
                   drag 0, an empty ControlSchedule: must equal plain
  +gravity, +drag, +controls (multiply controls every 10 steps, requires_grad), +snow (the left quarter of the disk
  is snow: hardening, singular-value clamp, Jp), +torch stress (the right quarter: a learnable scale times the
  fixed-corotated stress written in torch), +checkpoint (every 10 steps), all (everything together)

For each: forward time (no_grad) and forward+backward time per step (median over repeats of a T-step rollout, the
configurations run round-robin; wall clock and process CPU time, the latter robust to other processes on a shared
machine when threads = 1), the bytes autograd saves for backward per particle-step (unique storages of saved
tensors, torch.autograd.graph.saved_tensors_hooks), and the growth of the RSS of a fresh process while one rollout's
graph is alive (/proc/self/statm; it includes allocator slack and page granularity, so read it as a cross-check of
the saved bytes, not a precise figure).
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import statistics
import time

import torch
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode

from mpmtorch import ControlSchedule, FixedCorotated, Particles, Simulator, Snow, TorchStress
from mpmtorch.ops import reference
from mpmtorch.bench.meters import SavedBytes
from mpmtorch.bench.scenes import disk_particles


class ScaledCorotated(nn.Module):
    """A learnable scalar times the fixed-corotated Kirchhoff stress, in torch."""

    def __init__(self):
        super().__init__()
        self.scale = nn.Parameter(torch.tensor(1.0))

    def forward(self, F, mu, lam):
        ids = torch.zeros(F.shape[0], dtype=torch.int32, device=F.device)
        return self.scale.to(F.dtype) * reference.kirchhoff_stress(F, mu, lam, ids)


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def build(name: str, n_cells: int, steps: int, dtype: torch.dtype):
    """(simulator, particles, controls or None, checkpoint_every) of a configuration."""
    grid, body = disk_particles(n_cells, dtype=dtype)
    dt = Simulator(grid).stable_dt(body)
    feats = set(name.split("+")) if name != "all" else {"gravity", "drag", "controls", "snow", "torch", "checkpoint"}
    materials = [FixedCorotated()]
    gravity, drag, controls, ckpt = (0.0, 0.0), 0.0, None, 0
    if name == "declared-unused":
        materials += [Snow(), TorchStress(ScaledCorotated())]
        controls = ControlSchedule({}, "multiply")
    if "gravity" in feats:
        gravity = (0.0, -9.8)
    if "drag" in feats:
        drag = 1.0
    if "controls" in feats:
        controls = ControlSchedule.every(10, steps, body.n, "multiply", dtype=dtype)
    xr = body.x[:, 0] - 0.5
    mat = torch.zeros(body.n, dtype=torch.int64)
    if "snow" in feats:
        materials.append(Snow())
        mat[xr < -0.075] = len(materials) - 1
    if "torch" in feats:
        materials.append(TorchStress(ScaledCorotated()))
        mat[xr > 0.075] = len(materials) - 1
    body.material = mat
    if "checkpoint" in feats:
        ckpt = 10
    sim = Simulator(grid, materials, dt=dt, gravity=gravity, drag=drag)
    return sim, body, controls, ckpt


def forward(sim, body, controls, steps):
    with torch.no_grad():
        sim.rollout(body, steps, controls=controls)


def forward_backward(sim, body, controls, steps, ckpt, saved=None, rss=None):
    x = body.x.detach().clone().requires_grad_()
    p = Particles(x=x, mass=body.mass, vol=body.vol, E=body.E, nu=body.nu, material=body.material)
    before = rss_bytes() if rss is not None else 0
    if saved is not None:
        with saved:
            final = sim.rollout(p, steps, controls=controls, checkpoint_every=ckpt).final
    else:
        final = sim.rollout(p, steps, controls=controls, checkpoint_every=ckpt).final
    if rss is not None:
        rss.append(rss_bytes() - before)
    (final.x.sum() + final.F.sum()).backward()


CONFIGS = ["plain", "declared-unused", "gravity", "drag", "controls", "snow", "torch", "checkpoint", "all"]


class OpCounter(TorchDispatchMode):
    """Counts the ops (aten and mpmtorch kernels) dispatched while active."""

    def __init__(self):
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.count += 1
        return func(*args, **(kwargs or {}))


def ops_per_step(fn, t1: int = 10, t2: int = 20) -> tuple[float, int]:
    """(ops per step, set-up ops per rollout) of fn(steps), from rollouts of t1 and t2 steps."""
    counts = []
    for t in (t1, t2):
        with OpCounter() as c:
            fn(t)
        counts.append(c.count)
    per = (counts[1] - counts[0]) / (t2 - t1)
    return per, round(counts[0] - per * t1)


def timed(fn) -> tuple[float, float]:
    """(wall ms, process CPU ms) of one call."""
    w, c = time.perf_counter(), time.process_time()
    fn()
    return (time.perf_counter() - w) * 1e3, (time.process_time() - c) * 1e3


def rss_growth(name: str, n_cells: int, steps: int, dtype_name: str, threads) -> float:
    """RSS growth (bytes) while the graph of one rollout with gradients is alive, in a fresh process (so no heap
    left over from earlier rollouts absorbs it)."""
    if threads:
        torch.set_num_threads(threads)
    dtype = getattr(torch, dtype_name)
    sim, body, controls, ckpt = build(name, n_cells, steps, dtype)
    # A short rollout with gradients first: the first checkpointed call imports torch._dynamo (~70 MB of modules).
    forward_backward(sim, body, controls, 3, ckpt)
    rss = []
    forward_backward(sim, body, controls, steps, ckpt, rss=rss)
    return rss[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--grid", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    ap.add_argument("--no-rss", action="store_true", help="skip the fresh-process RSS measurement")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    scenes = {name: build(name, args.grid, args.steps, dtype) for name in CONFIGS}
    for sim, body, controls, ckpt in scenes.values():
        forward(sim, body, controls, 3)
        forward_backward(sim, body, controls, 3, ckpt)
    times = {name: {"fwd": [], "fb": []} for name in CONFIGS}
    for _ in range(args.repeats):  # round-robin, so a change in machine load spreads over every configuration
        for name, (sim, body, controls, ckpt) in scenes.items():
            times[name]["fwd"].append(timed(lambda: forward(sim, body, controls, args.steps)))
            times[name]["fb"].append(timed(lambda: forward_backward(sim, body, controls, args.steps, ckpt)))
    rss = {}
    if not args.no_rss:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(1, maxtasksperchild=1) as pool:
            for name in CONFIGS:
                rss[name] = pool.apply(rss_growth, (name, args.grid, args.steps, args.dtype, args.threads))
    rows = []
    for name, (sim, body, controls, ckpt) in scenes.items():
        saved = SavedBytes()
        forward_backward(sim, body, controls, args.steps, ckpt, saved)
        med = {k: [statistics.median(t[i] for t in times[name][k]) / args.steps for i in (0, 1)]
               for k in ("fwd", "fb")}
        ops = (ops_per_step(lambda t: forward(sim, body, controls, t)),
               ops_per_step(lambda t: forward_backward(sim, body, controls, t, ckpt)))
        rows.append((name, med, saved.nbytes / (body.n * args.steps), rss.get(name), ops))
    n = scenes["plain"][1].n
    print(f"{args.grid}-cell grid, {n} particles, {args.dtype}, T = {args.steps} steps, median of {args.repeats} "
          f"(round-robin), threads {torch.get_num_threads()}, os.cpu_count() {os.cpu_count()}")
    print("times per step in ms: wall clock, and process CPU time (robust to other processes on the machine)")
    print("ops/step: torch ops dispatched per step (aten and mpmtorch kernels, forward; forward+backward), and the "
          "set-up ops of one forward rollout")
    head = (f"{'config':<16} {'fwd wall':>8} {'fwd cpu':>8} {'vs plain':>8} {'f+b wall':>8} {'f+b cpu':>8} "
            f"{'vs plain':>8} {'saved B/part-step':>17} {'RSS growth MB':>13} {'ops/step fwd; f+b':>17} "
            f"{'set-up':>6}")
    print(head)
    print("-" * len(head))
    base = rows[0][1]
    for name, med, per, grow, ops in rows:
        label = name if name in ("plain", "declared-unused", "all") else "+" + name
        g = f"{grow / 1e6:>13.2f}" if grow is not None else f"{'-':>13}"
        o = f"{ops[0][0]:.1f}; {ops[1][0]:.1f}"
        print(f"{label:<16} {med['fwd'][0]:>8.3f} {med['fwd'][1]:>8.3f} {med['fwd'][1] / base['fwd'][1]:>7.2f}x "
              f"{med['fb'][0]:>8.3f} {med['fb'][1]:>8.3f} {med['fb'][1] / base['fb'][1]:>7.2f}x {per:>17.2f} {g} "
              f"{o:>17} {ops[0][1]:>6}")


if __name__ == "__main__":
    main()
