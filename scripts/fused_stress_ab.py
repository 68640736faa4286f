"""3D forward+backward of the peer ball with the stress fused into the substep op against the stress op then the
substep op (Simulator.fuse_stress), the two alternated every rollout in one process.

    python3 scripts/fused_stress_ab.py [--grid 32] [--rounds 11] [--threads 1] [--dtype float32]

Alternated in one process, so a change in the machine's speed falls on both alike (separate processes on a shared
machine differ by more than the effect). Prints the median time per step of each and the median of the rounds'
ratios (fused / two ops) with their range. README, Speed: "The 3D rotation kept for its VJP".
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

from mpmtorch.bench.peers.problem import MpmtorchRunner, build_peer_scene


def measure(grid: int, rounds: int, threads: int, dtype: str, steps: int = 100) -> dict:
    """{fused (bool): [seconds per forward+backward rollout, one per round]}."""
    runner = MpmtorchRunner(build_peer_scene(3, grid, steps), dtype, threads)
    times = {False: [], True: []}
    for fused in (False, True):  # warm-up: first-call costs out of the timings
        runner.sim.fuse_stress = fused
        runner.forward_backward()
    for i in range(rounds):
        for fused in (False, True) if i % 2 == 0 else (True, False):
            runner.sim.fuse_stress = fused
            start = time.perf_counter()
            runner.forward_backward()
            times[fused].append(time.perf_counter() - start)
    return times


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grid", type=int, default=32, help="cells per axis (default 32)")
    parser.add_argument("--rounds", type=int, default=11, help="alternated rounds (default 11)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    parser.add_argument("--steps", type=int, default=100, help="steps a rollout (default 100, the peer ball's)")
    args = parser.parse_args(argv)
    if args.grid < 16 or args.rounds < 1 or args.threads < 1 or args.steps < 1:
        parser.error("--grid must be >= 16, --rounds, --threads and --steps >= 1")
    times = measure(args.grid, args.rounds, args.threads, args.dtype, args.steps)
    ratios = [f / u for f, u in zip(times[True], times[False])]
    per_step = {k: statistics.median(v) * 1e3 / args.steps for k, v in times.items()}
    print(f"{args.grid}³ {args.dtype}, {args.threads} thread(s), forward+backward: fused {per_step[True]:.3f} ms a "
          f"step, two ops {per_step[False]:.3f}; fused / two ops {statistics.median(ratios):.2f}x (rounds "
          f"{min(ratios):.2f}-{max(ratios):.2f}x), median of {args.rounds}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
