"""float64 / float32 cost of the peer scene, measured in one process with the two dtypes alternated every rollout.

    python3 scripts/dtype_ab.py [--grid 128] [--rounds 15] [--threads 1]

Separate benchmark processes (`python3 -m mpmtorch.bench.step --dtype ...`) on a shared machine differ by more
than the float64 cost itself: three rounds of them gave 1.59x at 128² forward+backward, five more 1.38x, single
rounds 0.91-2.15x. Here both runners (mpmtorch.bench.peers.problem.MpmtorchRunner, the peer disk, 200 steps) live in
one process, and each round times float32 then float64, forward then forward+backward, so a change in the machine's
speed falls on both alike. It prints the median of the rounds' ratios, their range, and the median time per step.

Alternating the dtypes has a cost of its own: glibc's heap, laid out by one dtype's rollout, hands the other fresh
pages, and every second float64 forward+backward rollout took ~11,000 minor page faults (its 44 MB of new states) and
~20% longer, where a float64-only process takes none after its first rollouts. So each rollout's page faults are
counted (getrusage), and the ratio is printed a second time over the rounds in which neither rollout took more than
FAULTS_ALLOWED of them.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time

from mpmtorch.bench.peers.problem import MpmtorchRunner, build_peer_scene

DTYPES = ("float32", "float64")


FAULTS_ALLOWED = 1000  # minor page faults a rollout may take and still count as fault-free (~4 MB of new pages)


def minor_faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def measure(grid: int, rounds: int, threads: int, steps: int = 200) -> tuple[dict, dict]:
    """({(dtype, "fwd" | "fb"): [seconds per rollout, one per round]}, the same with the rollouts' minor page
    faults) for the 2D peer disk on `grid` cells."""
    scene = build_peer_scene(2, grid, steps)
    runners = {d: MpmtorchRunner(scene, d, threads) for d in DTYPES}
    for r in runners.values():  # warm-up: first-call costs out of the timings
        r.forward()
        r.forward_backward()
    times = {(d, m): [] for d in DTYPES for m in ("fwd", "fb")}
    faults = {key: [] for key in times}
    for _ in range(rounds):
        for d, r in runners.items():
            for mode, run in (("fwd", r.forward), ("fb", r.forward_backward)):
                faults_before, start = minor_faults(), time.perf_counter()
                run()
                times[(d, mode)].append(time.perf_counter() - start)
                faults[(d, mode)].append(minor_faults() - faults_before)
    return times, faults


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grid", type=int, default=128, help="cells per axis of the peer disk (default 128)")
    parser.add_argument("--rounds", type=int, default=15, help="alternated rounds (default 15)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = parser.parse_args(argv)
    if args.grid < 16 or args.rounds < 1 or args.threads < 1:
        parser.error("--grid must be >= 16, --rounds and --threads >= 1")
    steps = 200
    times, faults = measure(args.grid, args.rounds, args.threads, steps)
    for mode, label in (("fwd", "forward"), ("fb", "forward+backward")):
        ratios = [b / a for a, b in zip(times[("float32", mode)], times[("float64", mode)])]
        per_step = {d: statistics.median(times[(d, mode)]) * 1e3 / steps for d in DTYPES}
        print(f"{args.grid}², {args.threads} thread(s), {label}: float64 / float32 {statistics.median(ratios):.2f}x "
              f"(rounds {min(ratios):.2f}-{max(ratios):.2f}x); {per_step['float32']:.3f} / {per_step['float64']:.3f} "
              f"ms a step, median of {args.rounds}")
        clean = [r for r, f32, f64 in zip(ratios, faults[("float32", mode)], faults[("float64", mode)])
                 if max(f32, f64) <= FAULTS_ALLOWED]
        faulted = {d: sum(f > FAULTS_ALLOWED for f in faults[(d, mode)]) for d in DTYPES}
        summary = (f"{statistics.median(clean):.2f}x over the {len(clean)} fault-free rounds "
                   f"(range {min(clean):.2f}-{max(clean):.2f}x)" if clean else "no fault-free round")
        print(f"    rounds with > {FAULTS_ALLOWED} page faults: float32 {faulted['float32']}, float64 "
              f"{faulted['float64']}; {summary}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
