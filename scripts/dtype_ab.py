"""float64 / float32 cost of the peer scene, with the two dtypes alternated every rollout.

    python3 scripts/dtype_ab.py [--grid 128] [--rounds 15] [--threads 1] [--one-process] [--dim 3 --grid 32]

Separate benchmark processes (`python3 -m mpmtorch.bench.step --dtype ...`) on a shared machine differ by more
than the float64 cost itself: three rounds of them gave 1.59x at 128² forward+backward, five more 1.38x, single
rounds 0.91-2.15x. Here the two runners (mpmtorch.bench.peers.problem.MpmtorchRunner: the peer disk, 200 steps, or
with `--dim 3` the peer ball, 100) take turns: each round times float32 then float64, forward then forward+backward,
so a change in the machine's speed falls on both alike. It prints the median of the rounds' ratios, their range, and the median time per step.

Each dtype runs in a worker process of its own (this script with `--worker DTYPE`, one rollout per request line; the
main process waits while a worker runs), as a user's float32 or float64 job would. With `--one-process` both runners
share this process, which has a cost of its own: glibc's heap, laid out by one dtype's rollout, hands the other fresh
pages, and every second float64 forward+backward rollout took ~11,000 minor page faults (its 44 MB of new states) and
~20% longer. Either way each rollout's page faults are counted (getrusage), and the ratio is printed a second time
over the rounds in which neither rollout took more than FAULTS_ALLOWED of them.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import time

from mpmtorch.bench.peers.problem import MpmtorchRunner, build_peer_scene

DTYPES = ("float32", "float64")


FAULTS_ALLOWED = 1000  # minor page faults a rollout may take and still count as fault-free (~4 MB of new pages)


def minor_faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def measure(grid: int, rounds: int, threads: int, steps: int = 200, one_process: bool = False,
            dim: int = 2) -> tuple[dict, dict]:
    """({(dtype, "fwd" | "fb"): [seconds per rollout, one per round]}, the same with the rollouts' minor page
    faults) for the peer disk (dim 2) or ball (dim 3) on `grid` cells an axis: each round times float32 then float64, forward then
    forward+backward, each dtype in a worker process of its own (or both here with one_process)."""
    runners = (_local_runners if one_process else _worker_runners)(dim, grid, steps, threads)
    try:
        times = {(d, m): [] for d in DTYPES for m in ("fwd", "fb")}
        faults = {key: [] for key in times}
        for _ in range(rounds):
            for d in DTYPES:
                for mode in ("fwd", "fb"):
                    seconds, count = runners[d](mode)
                    times[(d, mode)].append(seconds)
                    faults[(d, mode)].append(count)
        return times, faults
    finally:
        for run in runners.values():
            run(None)


def _timed(runner: MpmtorchRunner, mode: str) -> tuple[float, int]:
    """(seconds, minor page faults) of one rollout of `runner`, forward ("fwd") or forward+backward ("fb")."""
    run = runner.forward if mode == "fwd" else runner.forward_backward
    faults_before, start = minor_faults(), time.perf_counter()
    run()
    return time.perf_counter() - start, minor_faults() - faults_before


def _warmed_runner(dtype: str, dim: int, grid: int, steps: int, threads: int) -> MpmtorchRunner:
    runner = MpmtorchRunner(build_peer_scene(dim, grid, steps), dtype, threads)
    runner.forward()  # warm-up: first-call costs out of the timings
    runner.forward_backward()
    return runner


def _local_runners(dim: int, grid: int, steps: int, threads: int) -> dict:
    """{dtype: run(mode) -> (seconds, faults); run(None) closes} with both runners in this process."""
    runners = {d: _warmed_runner(d, dim, grid, steps, threads) for d in DTYPES}
    return {d: (lambda mode, r=r: None if mode is None else _timed(r, mode)) for d, r in runners.items()}


def _worker_runners(dim: int, grid: int, steps: int, threads: int) -> dict:
    """{dtype: run(mode) -> (seconds, faults); run(None) ends the worker}, one worker process per dtype, talking
    one line per request over its stdin / stdout."""
    args = ["--dim", str(dim), "--grid", str(grid), "--threads", str(threads), "--steps", str(steps)]
    workers = {d: subprocess.Popen([sys.executable, os.path.abspath(__file__), *args, "--worker", d],
                                   stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
               for d in DTYPES}

    def reply(d: str) -> str:
        line = workers[d].stdout.readline()
        if not line:
            raise RuntimeError(f"the {d} worker process ended early (exit status {workers[d].wait()}); its error "
                               "is printed above")
        return line.strip()

    try:
        for d in DTYPES:
            if reply(d) != "ready":
                raise RuntimeError(f"the {d} worker process did not start as expected")
    except BaseException:
        for proc in workers.values():  # none left waiting on its stdin
            proc.kill()
            proc.wait()
        raise

    def runner(d: str):
        def run(mode):
            proc = workers[d]
            if mode is None:
                if proc.poll() is None:
                    proc.stdin.write("quit\n")
                    proc.stdin.flush()
                proc.wait(timeout=60)
                return None
            proc.stdin.write(mode + "\n")
            proc.stdin.flush()
            seconds, count = reply(d).split()
            return float(seconds), int(count)
        return run

    return {d: runner(d) for d in DTYPES}


def worker(dtype: str, dim: int, grid: int, steps: int, threads: int) -> int:
    """The worker side of _worker_runners: one warmed runner, one rollout per request line."""
    runner = _warmed_runner(dtype, dim, grid, steps, threads)
    print("ready", flush=True)
    for line in sys.stdin:
        mode = line.strip()
        if mode == "quit":
            break
        seconds, count = _timed(runner, mode)
        print(f"{seconds!r} {count}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dim", type=int, choices=(2, 3), default=2, help="the peer disk (2, default) or ball (3)")
    parser.add_argument("--grid", type=int, default=128, help="cells per axis (default 128)")
    parser.add_argument("--rounds", type=int, default=15, help="alternated rounds (default 15)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--steps", type=int, help="steps a rollout (default: the peer benchmark's, 200 in 2D, 100 in 3D)")
    parser.add_argument("--one-process", action="store_true",
                        help="both dtypes in this process (their heaps interact: see above)")
    parser.add_argument("--worker", choices=DTYPES, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.steps is None:
        args.steps = 200 if args.dim == 2 else 100
    if args.grid < 16 or args.rounds < 1 or args.threads < 1 or args.steps < 1:
        parser.error("--grid must be >= 16, --rounds, --threads and --steps >= 1")
    if args.worker:
        return worker(args.worker, args.dim, args.grid, args.steps, args.threads)
    steps = args.steps
    times, faults = measure(args.grid, args.rounds, args.threads, steps, one_process=args.one_process, dim=args.dim)
    where = "in one process" if args.one_process else "one worker process per dtype"
    print(f"{where}, rounds alternated")
    for mode, label in (("fwd", "forward"), ("fb", "forward+backward")):
        ratios = [b / a for a, b in zip(times[("float32", mode)], times[("float64", mode)])]
        per_step = {d: statistics.median(times[(d, mode)]) * 1e3 / steps for d in DTYPES}
        print(f"{args.grid}{'²' if args.dim == 2 else '³'}, {args.threads} thread(s), {label}: float64 / float32 {statistics.median(ratios):.2f}x "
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
