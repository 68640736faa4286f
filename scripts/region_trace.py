"""Where the time of a CPU substep goes, from a traced build's region events (csrc/cpu/region_trace.h).

    MPMTORCH_TRACE_REGIONS=1 python3 setup.py build_ext --inplace     # a traced build (a second checkout is best)
    MPMTORCH_TRACE_FILE=/tmp/trace.txt mpmtorch-bench-peers --grids 128 --peers warp --no-check --threads 2
    python3 scripts/region_trace.py /tmp/trace.txt [--skip 0.25]

For the forward (and, where traced, backward) kernels of the substep ops, it prints the distribution of a step's
time (percentiles, and the share of the total in steps slower than twice the median: stalls, a thread descheduled
inside a region), then per parallel region (by the calling function and line) the median time of the region, of each
thread's work inside it, and of the step's time outside every region (the calling thread alone). The first --skip
fraction of the steps (warm-up) is left out.
"""

from __future__ import annotations

import argparse
import bisect
import statistics
import sys
from collections import defaultdict
from dataclasses import dataclass

KINDS = {0: "region", 1: "thread work", 3: "forward", 4: "backward"}
STEP_KINDS = (3, 4)


@dataclass
class Event:
    kind: int
    thread: int
    begin: int
    end: int
    site: str

    @property
    def ns(self) -> int:
        return self.end - self.begin


def read_events(path: str) -> list[Event]:
    """The events of a trace file, in file order; a malformed line is an error naming the line."""
    events = []
    with open(path) as f:
        for number, line in enumerate(f, 1):
            parts = line.split(maxsplit=4)  # the site may hold spaces (a template's arguments)
            if len(parts) != 5:
                raise ValueError(f"{path}:{number}: expected 'kind thread begin_ns end_ns site', got {line!r}")
            kind, thread, begin, end = (int(p) for p in parts[:4])
            events.append(Event(kind, thread, begin, end, parts[4].strip()))
    return events


def percentile(sorted_values: list[float], q: float) -> float:
    return sorted_values[min(len(sorted_values) - 1, int(q * len(sorted_values)))]


def summarize(events: list[Event], kind: int, skip: float = 0.25) -> dict | None:
    """Step-time distribution and per-region medians (microseconds) for the steps of one kind, or None if none."""
    steps = sorted((e for e in events if e.kind == kind), key=lambda e: e.begin)
    steps = steps[int(len(steps) * skip):]
    if not steps:
        return None
    inner = sorted((e for e in events if e.kind in (0, 1)), key=lambda e: e.begin)
    starts = [e.begin for e in inner]
    durations = sorted(s.ns / 1e3 for s in steps)
    median = statistics.median(durations)
    total = sum(durations)
    per_site: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    outside = []
    threads = set()
    for step in steps:
        lo, hi = bisect.bisect_left(starts, step.begin), bisect.bisect_right(starts, step.end)
        in_step = [e for e in inner[lo:hi] if e.end <= step.end]
        covered = sum(e.ns for e in in_step if e.kind == 0)
        outside.append((step.ns - covered) / 1e3)
        sums: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        for e in in_step:
            if e.kind == 1:
                sums[e.site][f"thread {e.thread}"] += e.ns / 1e3
                threads.add(e.thread)
            else:
                sums[e.site]["region"] += e.ns / 1e3
        for site, values in sums.items():
            for key, value in values.items():
                per_site[site][key].append(value)
    return {
        "steps": len(steps),
        "median_us": median,
        "p10_us": percentile(durations, 0.10),
        "p90_us": percentile(durations, 0.90),
        "p99_us": percentile(durations, 0.99),
        "max_us": durations[-1],
        "stall_steps": sum(1 for d in durations if d > 2 * median),
        "stall_share": sum(d for d in durations if d > 2 * median) / total,
        "outside_us": statistics.median(outside),
        "threads": sorted(threads),
        "sites": {site: {key: statistics.median(v) for key, v in values.items()} for site, values in per_site.items()},
    }


def format_summary(name: str, s: dict) -> str:
    lines = [f"{name}: {s['steps']} steps; a step p10 {s['p10_us']:.1f}, median {s['median_us']:.1f}, p90 "
             f"{s['p90_us']:.1f}, p99 {s['p99_us']:.1f}, max {s['max_us']:.1f} us; {s['stall_steps']} steps over "
             f"twice the median hold {100 * s['stall_share']:.0f}% of the time",
             f"  outside every region (calling thread alone): median {s['outside_us']:.1f} us a step"]
    for site, values in sorted(s["sites"].items(), key=lambda kv: -kv[1].get("region", 0.0)):
        work = "  ".join(f"thread {t} {values.get(f'thread {t}', 0.0):6.1f}" for t in s["threads"])
        lines.append(f"  {site:44s} region {values.get('region', 0.0):7.1f} us   work: {work}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("trace", help="the file a traced build wrote (MPMTORCH_TRACE_FILE)")
    parser.add_argument("--skip", type=float, default=0.25, help="fraction of the first steps left out (warm-up)")
    args = parser.parse_args(argv)
    if not 0 <= args.skip < 1:
        parser.error(f"--skip must be in [0, 1), got {args.skip}")
    try:
        events = read_events(args.trace)
    except (OSError, ValueError) as e:
        print(f"region_trace: {e}", file=sys.stderr)
        return 2
    found = False
    for kind in STEP_KINDS:
        summary = summarize(events, kind, args.skip)
        if summary is not None:
            found = True
            print(format_summary(KINDS[kind], summary))
    if not found:
        print(f"region_trace: {args.trace} holds no substep kernel events (was the build traced, and did a substep "
              "op run?)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
