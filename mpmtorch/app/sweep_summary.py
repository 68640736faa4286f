"""``mpmtorch-sweep-summary DIR``: one table and one Pareto plot of a finished sweep.

    mpmtorch-morph -m optim=algorithm1,adam material.E=50,100      # writes outputs/multirun/morph/<job>/
    mpmtorch-sweep-summary outputs/multirun/morph                  # -> sweep_summary.csv, sweep_pareto.png there

Every run directory under ``DIR`` (a folder holding a ``metrics.json``, at any depth) becomes a row: the overrides that
distinguish it from the other runs, then its metrics. The overrides come from the run's ``.hydra/overrides.yaml``
(what was typed on the command line: ``optim=adam``); a run without one (``hydra.output_subdir=null``, a run written
by the studio) falls back to its ``config_resolved.yaml``, flattened to dotted keys (``optim.algorithm=adam``). Only
keys whose value differs between runs become columns; the full override list is kept in the ``overrides`` column.

The plot is the trade the sweep measures: optimization wall time (``wall_time_s``: the solver loop, not process start)
against the final loss, with the Pareto front (runs no other run beats on both) drawn and listed in the CSV.

A ``metrics.json`` that cannot be read (truncated by a killed job, not JSON, not an object) is skipped with a warning
that names the file; a folder with no readable run at all is an error.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import sys
import warnings
from dataclasses import dataclass, field
from typing import Any, Sequence

import yaml

METRICS_FILE = "metrics.json"
RESOLVED_CONFIG_FILE = "config_resolved.yaml"
OVERRIDES_FILE = os.path.join(".hydra", "overrides.yaml")
DEFAULT_CSV = "sweep_summary.csv"
DEFAULT_PLOT = "sweep_pareto.png"
# The metrics every row leads with, in this order; any other scalar in metrics.json follows, sorted by name.
LEADING_METRICS = ("wall_time_s", "loss", "initial_loss", "iterations", "converged", "iou",
                   "ejected_mass_fraction", "mass_outside_target")
# Folders never searched for runs: Hydra's own (.hydra), submitit's job logs, TensorBoard logs.
SKIPPED_DIRS = {".hydra", ".submitit", "tensorboard", "__pycache__"}
# Points get a text label when there are at most this many runs (more would overlap into an unreadable plot).
MAX_LABELLED_POINTS = 16


class SweepSummaryError(ValueError):
    """The folder holds no run that can be summarized."""


class SweepSummaryWarning(UserWarning):
    """A run (its metrics.json) was skipped."""


@dataclass
class Run:
    path: str                  # the run directory
    metrics: dict[str, Any]    # metrics.json
    params: dict[str, str]     # key -> value of the overrides (or of the resolved config), as text
    overrides: list[str]       # the override strings, as Hydra recorded them ([] without .hydra/overrides.yaml)
    params_from: str           # "overrides" or "config_resolved" or "none"

    @property
    def wall_time_s(self) -> float:
        return _as_float(self.metrics.get("wall_time_s"))

    @property
    def loss(self) -> float:
        return _as_float(self.metrics.get("loss"))


@dataclass
class SweepSummary:
    root: str
    runs: list[Run]
    keys: list[str]                                   # the distinguishing parameter keys (CSV columns)
    pareto: list[bool]                                # per run: on the wall-time / loss Pareto front
    skipped: list[tuple[str, str]] = field(default_factory=list)    # (metrics.json path, why)
    unfinished: list[str] = field(default_factory=list)             # run directories without a metrics.json


def _as_float(v: Any) -> float:
    """A metric as a float; NaN where it is missing, null (non-finite when written) or not a number."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return math.nan
    return float(v)


def _natural_key(path: str) -> list:
    """Sorts job folders 0, 1, ..., 10 as numbers, not as text."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path)]


def _read_metrics(path: str) -> dict[str, Any]:
    """metrics.json as a dict, or ValueError saying why it cannot be used."""
    try:
        with open(path) as f:
            data = json.load(f)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not valid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno}); "
                         f"the job may have been killed while writing it") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot be read ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"holds a JSON {type(data).__name__}, not an object of metrics")
    return data


def _flatten(d: Any, prefix: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
    else:
        out[prefix[:-1]] = _text(d)
    return out


def _text(v: Any) -> str:
    return json.dumps(v) if isinstance(v, (list, dict)) else str(v)


def _parse_override(s: str) -> tuple[str, str]:
    """``optim=adam`` -> (optim, adam); ``+a.b=1`` -> (a.b, 1); ``~a.b`` -> (a.b, <deleted>)."""
    key, sep, value = s.partition("=")
    deleted = key.startswith("~")
    key = key.lstrip("+~")
    return key, ("<deleted>" if deleted and not sep else value)


def _read_params(run_dir: str) -> tuple[dict[str, str], list[str], str]:
    """(params, overrides, source) of one run; a bad overrides.yaml falls back to the resolved config."""
    over_path = os.path.join(run_dir, OVERRIDES_FILE)
    if os.path.exists(over_path):
        try:
            with open(over_path) as f:
                overrides = yaml.safe_load(f) or []
            if isinstance(overrides, list) and all(isinstance(o, str) for o in overrides):
                return dict(_parse_override(o) for o in overrides), overrides, "overrides"
            warnings.warn(f"{over_path}: not a list of overrides; using {RESOLVED_CONFIG_FILE}", SweepSummaryWarning,
                          stacklevel=3)
        except (OSError, yaml.YAMLError) as exc:
            warnings.warn(f"{over_path}: cannot be read ({exc}); using {RESOLVED_CONFIG_FILE}", SweepSummaryWarning,
                          stacklevel=3)
    cfg_path = os.path.join(run_dir, RESOLVED_CONFIG_FILE)
    if os.path.exists(cfg_path):
        try:
            with open(cfg_path) as f:
                cfg = yaml.safe_load(f)
            if isinstance(cfg, dict):
                return _flatten(cfg), [], "config_resolved"
        except (OSError, yaml.YAMLError) as exc:
            warnings.warn(f"{cfg_path}: cannot be read ({exc}); this run has no parameters in the table",
                          SweepSummaryWarning, stacklevel=3)
    return {}, [], "none"


def _distinguishing_keys(runs: Sequence[Run]) -> list[str]:
    """Keys whose value differs between runs (or that some runs lack), in the order they first appear."""
    order: dict[str, None] = {}
    for r in runs:
        order.update(dict.fromkeys(r.params))
    missing = object()
    return [k for k in order if len({r.params.get(k, missing) for r in runs}) > 1]


def pareto_front(points: Sequence[tuple[float, float]]) -> list[bool]:
    """Per point (time, loss): True where no other point is at least as good on both and better on one.
    Points with a NaN coordinate are never on the front."""
    ok = [not (math.isnan(t) or math.isnan(l)) for t, l in points]
    front = []
    for i, (t, l) in enumerate(points):
        dominated = any(ok[j] and points[j][0] <= t and points[j][1] <= l and (points[j][0] < t or points[j][1] < l)
                        for j in range(len(points)) if j != i)
        front.append(ok[i] and not dominated)
    return front


def _find_run_dirs(root: str) -> tuple[list[str], list[str]]:
    """(folders holding a metrics.json, folders that look like a run but hold none) under ``root``."""
    with_metrics, unfinished = [], []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if d not in SKIPPED_DIRS)
        if METRICS_FILE in filenames:
            with_metrics.append(dirpath)
        elif RESOLVED_CONFIG_FILE in filenames:
            unfinished.append(dirpath)
    return sorted(with_metrics, key=_natural_key), sorted(unfinished, key=_natural_key)


def collect(root: str) -> SweepSummary:
    """Reads every run under ``root``. Unreadable metrics.json files are skipped with a SweepSummaryWarning naming
    them; raises SweepSummaryError when ``root`` is not a folder or holds no readable run."""
    if not os.path.isdir(root):
        raise SweepSummaryError(f"{root}: no such folder (give the sweep directory, e.g. outputs/multirun/morph)")
    run_dirs, unfinished = _find_run_dirs(root)
    runs: list[Run] = []
    skipped: list[tuple[str, str]] = []
    for d in run_dirs:
        path = os.path.join(d, METRICS_FILE)
        try:
            metrics = _read_metrics(path)
        except ValueError as exc:
            skipped.append((path, str(exc)))
            warnings.warn(f"skipping {path}: {exc}", SweepSummaryWarning, stacklevel=2)
            continue
        params, overrides, source = _read_params(d)
        runs.append(Run(path=d, metrics=metrics, params=params, overrides=overrides, params_from=source))
    if not runs:
        if skipped:
            raise SweepSummaryError(f"no readable run under {root}: all {len(skipped)} {METRICS_FILE} files were "
                                    f"skipped (first: {skipped[0][0]}: {skipped[0][1]})")
        n = len(unfinished)
        hint = (f"; {n} run director{'y' if n == 1 else 'ies'} there ({unfinished[0]}{', ...' if n > 1 else ''}) "
                f"hold{'s' if n == 1 else ''} no {METRICS_FILE} yet: running, failed or killed"
                if unfinished else "; a run directory holds one once its job has finished")
        raise SweepSummaryError(f"no runs under {root}: no {METRICS_FILE} found{hint}")
    keys = _distinguishing_keys(runs)
    pareto = pareto_front([(r.wall_time_s, r.loss) for r in runs])
    return SweepSummary(root=root, runs=runs, keys=keys, pareto=pareto, skipped=skipped, unfinished=unfinished)


def _metric_columns(runs: Sequence[Run]) -> list[str]:
    scalar = {}
    for r in runs:
        for k, v in r.metrics.items():
            if v is None or isinstance(v, (bool, int, float, str)):
                scalar[k] = None
            elif isinstance(v, dict):
                scalar.update({f"{k}.{kk}": None for kk, vv in v.items() if isinstance(vv, (bool, int, float))})
    lead = [k for k in LEADING_METRICS if k in scalar]
    return lead + sorted(k for k in scalar if k not in lead)


def _metric_value(metrics: dict, column: str) -> Any:
    if column in metrics:
        return metrics[column]
    head, _, tail = column.partition(".")
    sub = metrics.get(head)
    return sub.get(tail) if isinstance(sub, dict) else None


def write_csv(summary: SweepSummary, path: str) -> list[str]:
    """One row per run: run (relative to the sweep folder), the distinguishing keys, pareto, the metrics, overrides.
    Returns the column names."""
    metric_cols = _metric_columns(summary.runs)
    columns = ["run", *summary.keys, "pareto", *metric_cols, "overrides"]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for run, front in zip(summary.runs, summary.pareto):
            rel = os.path.relpath(run.path, summary.root)
            w.writerow([rel, *(run.params.get(k, "") for k in summary.keys), front,
                        *("" if (v := _metric_value(run.metrics, c)) is None else v for c in metric_cols),
                        " ".join(run.overrides)])
    return columns


def _label(summary: SweepSummary, run: Run) -> str:
    parts = [f"{k}={run.params[k]}" for k in summary.keys if k in run.params]
    return " ".join(parts) or os.path.relpath(run.path, summary.root)


def write_plot(summary: SweepSummary, path: str) -> None:
    """Wall time vs final loss, the Pareto front joined by a step line."""
    try:
        import matplotlib
    except ImportError:
        raise SweepSummaryError("the Pareto plot needs matplotlib: pip install 'mpmtorch[plot]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = [(r.wall_time_s, r.loss, front, r) for r, front in zip(summary.runs, summary.pareto)]
    finite = [p for p in pts if not (math.isnan(p[0]) or math.isnan(p[1]))]
    fig, ax = plt.subplots(figsize=(7.0, 4.8), dpi=120)
    try:
        rest = [p for p in finite if not p[2]]
        front = sorted((p for p in finite if p[2]), key=lambda p: (p[0], p[1]))
        if rest:
            ax.scatter([p[0] for p in rest], [p[1] for p in rest], s=28, color="0.55", label="dominated")
        if front:
            ax.step([p[0] for p in front], [p[1] for p in front], where="post", color="tab:red", lw=1.2)
            ax.scatter([p[0] for p in front], [p[1] for p in front], s=40, color="tab:red", zorder=3,
                       label="Pareto front")
        labelled = finite if len(finite) <= MAX_LABELLED_POINTS else front
        for t, l, _, run in labelled:
            ax.annotate(_label(summary, run), (t, l), textcoords="offset points", xytext=(4, 4), fontsize=7)
        losses = [p[1] for p in finite]
        # A log axis only where the losses span a decade: over a narrower range it only crowds the tick labels.
        if losses and min(losses) > 0 and max(losses) > 10 * min(losses):
            ax.set_yscale("log")
        ax.set_xlabel("optimization wall time [s] (metrics.json wall_time_s)")
        ax.set_ylabel("final loss")
        n_missing = len(pts) - len(finite)
        ax.set_title(f"{len(finite)} runs in {os.path.basename(os.path.abspath(summary.root))}"
                     + (f" ({n_missing} without a finite time or loss, not drawn)" if n_missing else ""), fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        if finite:
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(path)
    finally:
        plt.close(fig)


def summarize(root: str, csv_path: str | None = None, plot_path: str | None = None,
              plot: bool = True) -> tuple[SweepSummary, str, str | None]:
    """Collects the runs under ``root`` and writes the CSV (default ``root/sweep_summary.csv``) and the Pareto plot
    (default ``root/sweep_pareto.png``). Returns (summary, csv path, plot path or None)."""
    summary = collect(root)
    csv_path = csv_path or os.path.join(root, DEFAULT_CSV)
    write_csv(summary, csv_path)
    if not plot:
        return summary, csv_path, None
    plot_path = plot_path or os.path.join(root, DEFAULT_PLOT)
    write_plot(summary, plot_path)
    return summary, csv_path, plot_path


def main(argv: Sequence[str] | None = None) -> None:
    prog = "mpmtorch-sweep-summary"
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0].split(": ", 1)[-1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dir", help="the sweep directory (e.g. outputs/multirun/morph); searched at any depth")
    parser.add_argument("--csv", help=f"where to write the table (default: DIR/{DEFAULT_CSV})")
    parser.add_argument("--plot", help=f"where to write the Pareto plot (default: DIR/{DEFAULT_PLOT})")
    parser.add_argument("--no-plot", action="store_true", help="write the table only")
    args = parser.parse_args(argv)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", SweepSummaryWarning)
        try:
            summary, csv_path, plot_path = summarize(args.dir, args.csv, args.plot, plot=not args.no_plot)
        except (SweepSummaryError, OSError) as exc:
            for w in caught:
                print(f"{prog}: warning: {w.message}", file=sys.stderr)
            raise SystemExit(f"{prog}: {exc}") from None
    for w in caught:
        print(f"{prog}: warning: {w.message}", file=sys.stderr)
    n_front = sum(summary.pareto)
    print(f"{prog}: {len(summary.runs)} runs ({n_front} on the Pareto front), varying: "
          f"{', '.join(summary.keys) or 'nothing'}")
    if summary.skipped:
        print(f"{prog}: skipped {len(summary.skipped)} unreadable {METRICS_FILE} (see the warnings above)")
    if summary.unfinished:
        print(f"{prog}: {len(summary.unfinished)} run directories hold no {METRICS_FILE} (running, failed or killed): "
              f"{', '.join(os.path.relpath(d, summary.root) for d in summary.unfinished)}")
    print(f"{prog}: table {csv_path}" + (f", plot {plot_path}" if plot_path else ""))


if __name__ == "__main__":
    main()
