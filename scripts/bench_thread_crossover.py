"""Where do two threads start to pay? Per grid size, in rounds: 1 thread, 2 threads with threads for every op
(MPMTORCH_MIN_PARTICLES_FOR_THREADS=0), 2 threads with the built-in limit (ops of fewer particles on one thread,
csrc/cpu/parallel_cpu.h). One `python3 -m mpmtorch.bench.step` process per run (the limit is read once per process),
float32, 200 steps, 5 repeats each; prints each configuration's range and median over the rounds, in ms per step.

    python3 scripts/bench_thread_crossover.py --grids 32 48 64 80 128 --rounds 7 [--small]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

CONFIGS = {"1 thread": ("1", None), "2 threads, every op": ("2", "0"), "2 threads, the limit": ("2", None)}


def run(grid: int, threads: str, limit: str | None, extra: list) -> dict:
    env = dict(os.environ)
    env.pop("MPMTORCH_MIN_PARTICLES_FOR_THREADS", None)
    if limit is not None:
        env["MPMTORCH_MIN_PARTICLES_FOR_THREADS"] = limit
    out = subprocess.run([sys.executable, "-m", "mpmtorch.bench.step", "--grids", str(grid), "--steps", "200",
                          "--threads", threads, "--repeats", "5", "--json", "--backends", "compiled"] + extra,
                         env=env, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--grids", type=int, nargs="+", default=[32, 48, 64, 80, 128])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--small", action="store_true", help="bench.step's small scene (~50 particles) instead")
    args = ap.parse_args()
    extra = ["--small"] if args.small else []
    rows: dict = {}
    for _ in range(args.rounds):  # configurations alternate, so a noisy minute hits all of them
        for grid in args.grids:
            for name, (threads, limit) in CONFIGS.items():
                rows.setdefault((grid, name), []).append(run(grid, threads, limit, extra))
    print(f"load average {os.getloadavg()[0]:.2f}, {args.rounds} rounds, float32, ms per step (range, median)")
    for grid in args.grids:
        n = rows[(grid, "1 thread")][0]["n_particles"]
        cells = []
        for name in CONFIGS:
            f = [r["forward_ms"] for r in rows[(grid, name)]]
            fb = [r["forward_backward_ms"] for r in rows[(grid, name)]]
            cells.append(f"{name}: fwd {min(f):.3f}-{max(f):.3f}, f+b {min(fb):.3f}-{max(fb):.3f} "
                         f"(median {statistics.median(fb):.3f})")
        print(f"{grid}² ({n} particles) | " + " | ".join(cells))


if __name__ == "__main__":
    main()
