"""Two runs side by side on the Morph tab: a row of metrics per run, read from what the CLI writes, and for one
simulated time the frame of each run that shows it.

The runs are named by their folder under the outputs folder and found only through :func:`runs.safe_path`, so a name
from the browser never reaches a file outside it. Time is shared, not frame index: two runs may record frames at
different steps or use different time steps, and the scrub slider is in simulated seconds
(:meth:`views.Replay.index_at`; a run shorter than t shows its last frame).

A finished run's row comes from its metrics.json; a run in progress or stopped (or killed) has only its checkpoints,
so its loss and iterations are those of the newest one and the metrics the CLI computes at the end are missing.
"""

from __future__ import annotations

import math
import os
from typing import Optional

from . import runs

# (key of summary(), column heading) in the order the table shows them.
COLUMNS = (
    ("run", "run"), ("status", "status"), ("loss", "loss"), ("initial_loss", "initial loss"), ("iou", "IoU"),
    ("ejected_mass_fraction", "ejected mass"), ("iterations", "iterations"), ("wall_time_s", "wall time (s)"),
)


def run_directory(outputs: str, name) -> Optional[str]:
    """The run directory ``outputs/name`` if ``name`` is one folder holding a config_resolved.yaml, else None."""
    name = "" if name is None else str(name)
    if not name or "/" in name or os.sep in name or name in (".", ".."):
        return None
    found = runs.safe_path(outputs, name, "config_resolved.yaml")
    return None if found is None else os.path.dirname(found)


def summary(directory: str) -> dict:
    """The metrics of one run: loss, initial loss, IoU, ejected mass fraction, iterations, wall time (s), status.

    Values the run directory does not hold yet are None."""
    prog = runs.read_progress(directory)
    m = prog["metrics"]
    row = {"run": os.path.basename(directory)}
    if m is not None:
        row.update(status="failed" if m.get("failed") else "finished", loss=m.get("loss"),
                   initial_loss=m.get("initial_loss"), iou=m.get("iou"),
                   ejected_mass_fraction=m.get("ejected_mass_fraction"), iterations=m.get("iterations"),
                   wall_time_s=m.get("wall_time_s"))
        return row
    losses = prog["losses"]
    row.update(status=f"unfinished (checkpoint at iteration {prog['iteration']})" if prog["stages"] else
               "unfinished (no checkpoint yet)",
               loss=losses[-1] if losses else None, initial_loss=losses[0] if losses else None, iou=None,
               ejected_mass_fraction=None, iterations=prog["iteration"], wall_time_s=prog["wall_time_s"])
    return row


def _cell(key: str, value) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool) or isinstance(value, str):
        return str(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if key == "ejected_mass_fraction":
        return f"{100 * value:.2f} %"
    if key == "wall_time_s":
        return f"{value:.1f}"
    if key == "iou":
        return f"{value:.3f}"
    return f"{value:.4g}"


def table_rows(summaries: list[dict]) -> list[dict]:
    """The summaries as table rows of strings, one key per column."""
    return [{key: _cell(key, s.get(key)) for key, _ in COLUMNS} for s in summaries]


def shared_duration(replays) -> float:
    """The scrub slider's range (s): the longer of the runs."""
    return max((r.duration for r in replays), default=0.0)
