"""CPU kernel levels side by side: the step benchmark (mpmtorch.bench.step) once per built instruction-set level.

setup.py builds the CPU kernels once per level (mpmtorch/_cpu_<level>.so: baseline, avx2, avx512, and native where
built with MPMTORCH_CPU_LEVELS=...,native), and import loads one. This benchmark runs the step benchmark's scene in a
fresh interpreter per level (MPMTORCH_CPU_KERNELS=<level>), the levels taking turns in every round so that a change
of machine load falls on all of them alike, and reports per level the median over rounds of

  forward_ms, forward_backward_ms            wall ms per step
  forward_cpu_ms, forward_backward_cpu_ms    process CPU ms per step (with 1 thread: the wall time without waits)
  cpu_vs_<ref>                               CPU-time ratio level / ref for forward+backward (ref: native if built,
                                             else the highest level): 1.10 means 10% slower than ref

``python -m mpmtorch.bench.isa --grids 64 128 --steps 200 --rounds 5 --threads 1`` prints a table (``--json``: one
JSON object per row). ``--dtypes float32 float64`` runs each level in both dtypes, a fresh interpreter per (level,
dtype), taking turns in every round as the levels do, and adds per float64 row

  forward_vs_float32, forward_backward_vs_float32   CPU-time ratio float64 / float32 at the same level and grid

(one dtype per process, as a user runs it; with both in one process, float64 measured 1.59-1.70x at 128² where
this measured 1.21-1.79x).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from typing import Optional, Sequence

from .machine import banner, machine_info
from .meters import print_rows

KEYS = ("forward_ms", "forward_backward_ms", "forward_cpu_ms", "forward_backward_cpu_ms")


def built_levels() -> tuple:
    from .. import _build_info

    return tuple(getattr(_build_info, "CPU_LEVELS", ()))


def _one_run(level: str, grids: Sequence[int], steps: int, threads: int, dtype: str) -> list[dict]:
    env = dict(os.environ, MPMTORCH_CPU_KERNELS=level)
    cmd = [sys.executable, "-m", "mpmtorch.bench.step", "--grids", *map(str, grids), "--steps", str(steps),
           "--threads", str(threads), "--repeats", "1", "--dtype", dtype, "--backends", "compiled", "--json"]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"isa benchmark: the step benchmark with MPMTORCH_CPU_KERNELS={level} failed "
                           f"(exit {out.returncode}): {out.stderr.strip()[-2000:]}")
    return [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]


def isa_benchmark(levels: Optional[Sequence[str]] = None, grids: Sequence[int] = (64, 128), steps: int = 200,
                  rounds: int = 5, threads: int = 1, dtype: str = "float32",
                  dtypes: Optional[Sequence[str]] = None) -> list[dict]:
    """One row per (level, dtype, grid): medians over ``rounds`` of the step benchmark's per-step times; see the
    module docstring. ``dtypes`` (default: ``[dtype]``) are run in turn with the levels."""
    dtypes = tuple(dtypes) if dtypes else (dtype,)
    levels = tuple(levels) if levels else built_levels()
    if not levels:
        raise ValueError("isa benchmark: this build records no CPU kernel levels (an old build with the kernels in "
                         "_C); rebuild it with `pip install -e .`.")
    missing = [level for level in levels if level not in built_levels()]
    if missing:
        raise ValueError(f"isa benchmark: levels {missing} are not built (built: {', '.join(built_levels())}); build "
                         "them with MPMTORCH_CPU_LEVELS=baseline,avx2,avx512,native pip install -e .")
    samples: dict = {}
    for _ in range(rounds):
        for level in levels:
            for dt in dtypes:
                for row in _one_run(level, grids, steps, threads, dt):
                    samples.setdefault((level, dt, row["grid"]), []).append(row)
    ref = "native" if "native" in levels else levels[-1]
    rows = []
    for (level, dt, grid), runs in samples.items():
        row = {"name": "isa", "level": level, "grid": grid, "n_particles": runs[0]["n_particles"], "dtype": dt,
               "threads": threads, "steps": steps, "rounds": rounds}
        row.update({k: statistics.median(r[k] for r in runs) for k in KEYS})
        rows.append(row)
    for row in rows:
        base = next(r for r in rows if r["level"] == ref and r["dtype"] == row["dtype"] and r["grid"] == row["grid"])
        row[f"cpu_vs_{ref}"] = row["forward_backward_cpu_ms"] / base["forward_backward_cpu_ms"]
        row[f"forward_cpu_vs_{ref}"] = row["forward_cpu_ms"] / base["forward_cpu_ms"]
        single = next((r for r in rows if r["level"] == row["level"] and r["dtype"] == "float32"
                       and r["grid"] == row["grid"]), None)
        if row["dtype"] == "float64" and single is not None:
            row["forward_vs_float32"] = row["forward_cpu_ms"] / single["forward_cpu_ms"]
            row["forward_backward_vs_float32"] = row["forward_backward_cpu_ms"] / single["forward_backward_cpu_ms"]
    return rows


def format_table(rows: list[dict]) -> str:
    ref = next(k[len("cpu_vs_"):] for k in rows[0] if k.startswith("cpu_vs_"))
    both = any("forward_vs_float32" in r for r in rows)
    head = (f"{'level':<9} {'dtype':<8} {'grid':>5} {'particles':>9} {'fwd ms':>8} {'f+b ms':>8} {'cpu fwd':>8} "
            f"{'cpu f+b':>8} {'fwd/' + ref:>11} {'f+b/' + ref:>11}" + (f" {'fwd/f32':>8} {'f+b/f32':>8}" if both else ""))
    lines = [head, "-" * len(head)]
    for r in sorted(rows, key=lambda r: (r["grid"], r["level"], r["dtype"])):
        line = (f"{r['level']:<9} {r['dtype']:<8} {r['grid']:>5} {r['n_particles']:>9} {r['forward_ms']:>8.3f} "
                f"{r['forward_backward_ms']:>8.3f} {r['forward_cpu_ms']:>8.3f} {r['forward_backward_cpu_ms']:>8.3f} "
                f"{r['forward_cpu_vs_' + ref]:>11.3f} {r['cpu_vs_' + ref]:>11.3f}")
        if "forward_vs_float32" in r:
            line += f" {r['forward_vs_float32']:>8.3f} {r['forward_backward_vs_float32']:>8.3f}"
        lines.append(line)
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> None:
    ap = argparse.ArgumentParser(description="The step benchmark once per built CPU kernel level, side by side.")
    ap.add_argument("--levels", nargs="+", default=None, help="default: every level this build has")
    ap.add_argument("--grids", type=int, nargs="+", default=[64, 128])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=5, help="each level runs once per round; medians over rounds")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    ap.add_argument("--dtypes", choices=["float32", "float64"], nargs="+", default=None,
                    help="several dtypes in turn (overrides --dtype); with both, float64 rows get their ratio to float32")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    rows = isa_benchmark(args.levels, args.grids, args.steps, args.rounds, args.threads, args.dtype, args.dtypes)
    if not args.json:
        print(banner(machine_info(args.threads), f"{args.threads} thread(s), medians of {args.rounds} rounds"))
    print_rows(rows, args.json, format_table)


if __name__ == "__main__":
    main()
