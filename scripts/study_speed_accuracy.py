"""Speed-accuracy study of mpmtorch-morph (issue 7): wall time, peak memory and result quality per setting.

    python3 scripts/study_speed_accuracy.py                          # the whole sweep (~15 min on 2 shared cores)
    python3 scripts/study_speed_accuracy.py --only presets           # rerun some axes / settings, keep the rest
    python3 scripts/study_speed_accuracy.py --report-only            # rebuild the CSV, table and plot
    python3 scripts/study_speed_accuracy.py --settings experiments/study/beyond_f.yaml   # the beyond-F knobs

A settings file may name several scenes (``scenes: {name: [overrides]}``, each setting's ``scene``; default: the one
scene ``experiment=study_base``), its outputs (``out_name``, default ``speed_accuracy``) and its title. Times are
normalized, and the Pareto front drawn, within each scene: only runs of one problem compare.

The settings are in ``experiments/study/speed_accuracy.yaml``: one-at-a-time variations around
``experiment=study_base`` (``experiments/study/experiment/study_base.yaml``) plus the quality presets. Each setting
is one Hydra multirun of the morph app, its repeats being ``run_name=r0,r1,...`` under the basic launcher::

    python3 -m mpmtorch.app.morph -m --config-dir experiments/study experiment=study_base <overrides> \\
        run_name=r0,r1,r2 hydra.sweep.dir=<runs_dir>/<setting> hydra/launcher=basic

Measurements:
  wall_time_s  ``metrics.json`` of each repeat (run_morph's own clock: optimization, the per-iteration evaluation
               of the final state, the final rollout and metrics; not Python start-up); the median of the repeats.
  cpu_s        user + system CPU time of the setting's process (``os.wait4``) minus that of a process that only
               imports the app, divided by the repeats. One thread, so it is the work done, and it is far less
               sensitive to other jobs on the machine than the wall time is.
  peak_rss_mb  the setting's process peak resident set (``ru_maxrss`` from ``os.wait4``, one process per setting,
               so the peak is that setting's), and ``rss_above_import_mb``, the same minus the peak RSS of the
               import-only process: what the optimization itself added.
  quality      the run's own ``loss`` (normalized grid-mass loss on its own grid), ``iou`` and
               ``ejected_mass_fraction``; and the same final particles scored on one common reference (a 64-cell
               grid, ppc-4 target, 128-px masks): ``ref_loss``, ``ref_iou``, ``ref_ejected`` -- the columns that
               compare across grid resolutions and particle counts.
Writes docs/study/speed_accuracy.csv, speed_accuracy.md and pareto.png.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import statistics
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

import torch
from omegaconf import OmegaConf

from mpmtorch.bench.machine import banner as machine_banner, build_stamp, machine_info

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STUDY_DIR = os.path.join(REPO, "experiments", "study")
SETTINGS = os.path.join(STUDY_DIR, "speed_accuracy.yaml")
OUT_DIR = os.path.join(REPO, "docs", "study")
SETTING_TIMEOUT_S = 600
IMPORTS = "import hydra, mpmtorch.app.morph, mpmtorch.app.build"
# A near-empty morph job: its CPU time is the fixed cost of a job, subtracted from every setting's CPU time.
NULL_OVERRIDES = ["sim.n_cells=16", "sim.steps=1", "control.stride=1", "optim.max_iterations=0"]
NULL_REPEATS = 3


def _extension_stamp(build: str) -> str:
    """The extension part of a build stamp (commits that touch no compiled code do not change a timing)."""
    return (build or "").rsplit("extension built", 1)[-1]


def banner(info: dict) -> str:
    return machine_banner(info, f"{info['threads']} thread per job (sim.threads=1, OMP_NUM_THREADS=1)")


def _child_env() -> dict:
    env = dict(os.environ)
    env["OMP_NUM_THREADS"] = "1"
    env["MKL_NUM_THREADS"] = "1"
    env["PYTHONPATH"] = REPO + os.pathsep + env.get("PYTHONPATH", "")
    return env


def run_measured(cmd: list, log_path: str, timeout_s: float = SETTING_TIMEOUT_S) -> dict:
    """Run ``cmd`` as a child process; its exit status, wall time, CPU time and peak RSS (os.wait4)."""
    with open(log_path, "w") as log:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=REPO, env=_child_env(), stdout=log, stderr=subprocess.STDOUT)
        killer = threading.Timer(timeout_s, proc.kill)
        killer.start()
        try:
            _, status, ru = os.wait4(proc.pid, 0)
        finally:
            killer.cancel()
        proc.returncode = os.waitstatus_to_exitcode(status)
    return {"rc": proc.returncode, "process_wall_s": time.perf_counter() - t0, "cpu_s": ru.ru_utime + ru.ru_stime,
            "maxrss_mb": ru.ru_maxrss / 1024.0}


def import_baseline(runs_dir: str) -> dict:
    """CPU time and peak RSS of a process that only imports the app, and the fixed CPU cost of one morph job.

    The job cost comes from a multirun of NULL_REPEATS jobs of a near-empty problem (NULL_OVERRIDES): Hydra's
    composition and launcher, building the scene, one 1-step rollout, the metrics and the two-frame GIF. Medians of 3.
    """
    imp = [run_measured([sys.executable, "-c", IMPORTS], os.path.join(runs_dir, "import_baseline.log"))
           for _ in range(3)]
    cpu_import = statistics.median(r["cpu_s"] for r in imp)
    null_dir = os.path.join(runs_dir, "_null")
    cmd = [sys.executable, "-m", "mpmtorch.app.morph", "-m", "--config-dir", STUDY_DIR, "experiment=study_base",
           *NULL_OVERRIDES, "run_name=" + ",".join(f"r{i}" for i in range(NULL_REPEATS)),
           f"hydra.sweep.dir={null_dir}", "hydra/launcher=basic"]
    os.makedirs(null_dir, exist_ok=True)
    null = [run_measured(cmd, os.path.join(null_dir, "sweep.log")) for _ in range(3)]
    cpu_null = statistics.median(r["cpu_s"] for r in null)
    return {"cpu_s": cpu_import, "maxrss_mb": statistics.median(r["maxrss_mb"] for r in imp),
            "job_cpu_s": max(0.0, (cpu_null - cpu_import) / NULL_REPEATS)}


def reference_scorer(ref_cfg):
    """A function (run dir) -> ref_loss, ref_iou, ref_ejected: the final particles scored on one common grid."""
    from mpmtorch.app import build
    from mpmtorch.app.pictures import PictureContext
    from mpmtorch.physics.grid import Grid
    from mpmtorch.control.losses import GridMassLoss
    from mpmtorch.shapes.pointcloud_io import load_particles

    grid = Grid.square(int(ref_cfg.n_cells))
    cache = {}

    def score(run_dir: str, start: bool = False) -> dict:
        cfg = OmegaConf.load(os.path.join(run_dir, "config_resolved.yaml"))
        key = json.dumps(OmegaConf.to_container(cfg.target.region), sort_keys=True)
        if key not in cache:
            tcfg = OmegaConf.create({"region": OmegaConf.to_container(cfg.target.region), "ppc": ref_cfg.ppc})
            tx, tm, region = build.make_target_points(tcfg, grid, torch.float64, 0)
            pics = PictureContext(grid, region, int(ref_cfg.render_px), 2, "compiled",
                                  rest_density=float(cfg.scene.density))
            cache[key] = (tx, tm * float(cfg.scene.density), pics)
        tx, tm, pics = cache[key]
        p = load_particles(os.path.join(run_dir, "final.npz")).particles
        x, mass = p.x.to(torch.float64), p.mass.to(torch.float64)
        loss = GridMassLoss(tx, tm, grid, mass, order=2)
        shape = pics.shape_metrics(x, mass, tx)
        out = {"ref_loss": float(loss(SimpleNamespace(x=x))), "ref_iou": shape["iou"],
               "ref_ejected": shape["ejected_mass_fraction"]}
        if start:
            # The same score of the starting state (a disk at rest), the "no optimization" point.
            p0 = load_particles(os.path.join(run_dir, "initial.npz")).particles
            x0 = p0.x.to(torch.float64)
            s0 = pics.shape_metrics(x0, mass, tx)
            out.update({"start_ref_loss": float(loss(SimpleNamespace(x=x0))), "start_ref_iou": s0["iou"],
                        "start_ref_ejected": s0["ejected_mass_fraction"]})
        return out

    return score


DEFAULT_SCENES = {"study_base": ["experiment=study_base"]}


def _multirun(overrides, repeats: int, sweep_dir: str, base_cpu: dict, scene=("experiment=study_base",)):
    """One Hydra multirun of the morph app over run_name=r0..r{repeats-1}: (process measurements, metrics list)."""
    cmd = [sys.executable, "-m", "mpmtorch.app.morph", "-m", "--config-dir", STUDY_DIR, *scene,
           *overrides, "run_name=" + ",".join(f"r{i}" for i in range(repeats)),
           f"hydra.sweep.dir={sweep_dir}", "hydra/launcher=basic", "logging.progress=false"]
    os.makedirs(sweep_dir, exist_ok=True)
    proc = run_measured(cmd, os.path.join(sweep_dir, "sweep.log"))
    proc["cpu_per_run_s"] = max(0.0, (proc["cpu_s"] - base_cpu["cpu_s"]) / repeats - base_cpu.get("job_cpu_s", 0.0))
    metrics = []
    for i in range(repeats):
        path = os.path.join(sweep_dir, str(i), "metrics.json")
        if os.path.exists(path):
            with open(path) as f:
                metrics.append(json.load(f))
    return proc, metrics


def run_setting(setting, repeats: int, runs_dir: str, base_cpu: dict, score, paired: bool = True,
                scenes=None) -> dict:
    """Run one setting (and, paired, one base run of its scene just before it, so its time can be read as a ratio
    to a base measured under the same machine load)."""
    name = setting["name"]
    scenes = scenes or DEFAULT_SCENES
    scene_name = setting.get("scene", next(iter(scenes)))
    scene = scenes[scene_name]
    sweep_dir = os.path.join(runs_dir, name.replace("=", "_"))
    row = {"name": name, "scene": scene_name, "axis": setting["axis"], "overrides": " ".join(setting["overrides"]),
           "repeats": repeats,
           "command": " ".join(["python3", "-m", "mpmtorch.app.morph", "-m", "--config-dir", "experiments/study",
                                *scene, *setting["overrides"], "hydra/launcher=basic"])}
    if paired and setting["overrides"]:
        bproc, bm = _multirun([], 1, os.path.join(sweep_dir, "_paired_base"), base_cpu, scene)
        if bm:
            row["pair_base_wall_s"] = bm[0]["wall_time_s"]
            row["pair_base_cpu_s"] = bproc["cpu_per_run_s"]
    proc, metrics = _multirun(setting["overrides"], repeats, sweep_dir, base_cpu, scene)
    row["rc"] = proc["rc"]
    if proc["rc"] != 0 or len(metrics) != repeats:
        row["error"] = f"exit status {proc['rc']}, {len(metrics)}/{repeats} metrics.json; see {sweep_dir}/sweep.log"
        return row
    m0 = metrics[0]
    cfg = OmegaConf.load(os.path.join(sweep_dir, "0", "config_resolved.yaml"))
    times = [m["wall_time_s"] for m in metrics]
    losses = [m["loss"] for m in metrics]
    row.update({
        "n_particles": m0["n_particles"], "n_cells": int(cfg.sim.n_cells), "steps": int(cfg.sim.steps),
        "dt": m0["dt"], "ppc": float(cfg.scene.ppc), "order": int(cfg.sim.order), "dtype": cfg.sim.dtype,
        "stride": int(cfg.control.stride), "n_controls": len(range(0, int(cfg.sim.steps), int(cfg.control.stride))),
        "optim": cfg.optim.algorithm, "max_iterations": int(cfg.optim.max_iterations), "tol": _tol(cfg.optim),
        "iterations": m0["iterations"], "converged": m0["converged"],
        "wall_time_s": statistics.median(times), "wall_time_min_s": min(times), "wall_time_max_s": max(times),
        "cpu_s": proc["cpu_per_run_s"],
        "peak_rss_mb": proc["maxrss_mb"], "rss_above_import_mb": proc["maxrss_mb"] - base_cpu["maxrss_mb"],
        "initial_loss": m0["initial_loss"], "loss": m0["loss"], "iou": m0.get("iou"),
        "ejected_mass_fraction": m0.get("ejected_mass_fraction"),
        "rejected_nonfinite": m0["stages"][-1].get("rejected_nonfinite", 0),
        "stop_reason": m0.get("stop_reason", ""),
        # The final loss terms (unweighted), e.g. the velocity and deformation penalties of a stiff body.
        "terms": " ".join(f"{k}={v:.3g}" for k, v in sorted(m0.get("loss_terms", {}).items())),
        # CPU runs are deterministic: every repeat must give the same loss.
        "repeats_agree": max(losses) - min(losses) <= 1e-12 * max(1.0, abs(losses[0])),
    })
    if "pair_base_wall_s" not in row:
        row["pair_base_wall_s"], row["pair_base_cpu_s"] = row["wall_time_s"], row["cpu_s"]
    row.update(score(os.path.join(sweep_dir, "0"), start=not setting["overrides"]))
    return row


def pareto_front(rows, x="wall_time_s", y="ref_iou") -> set:
    """Names of the rows no other row beats in both x (lower) and y (higher)."""
    front = set()
    for r in rows:
        if not any(o[x] <= r[x] and o[y] >= r[y] and (o[x] < r[x] or o[y] > r[y]) for o in rows):
            front.add(r["name"])
    return front


CSV_COLUMNS = ["name", "scene", "axis", "overrides", "n_particles", "n_cells", "steps", "dt", "ppc", "order", "dtype",
               "stride", "n_controls", "optim", "max_iterations", "tol", "iterations", "converged", "repeats",
               "wall_time_s", "wall_time_min_s", "wall_time_max_s", "pair_base_wall_s", "wall_vs_base", "norm_wall_s",
               "cpu_s", "pair_base_cpu_s", "cpu_vs_base", "norm_cpu_s",
               "peak_rss_mb", "rss_above_import_mb", "initial_loss", "loss", "iou", "ejected_mass_fraction",
               "ref_loss", "ref_iou", "ref_ejected", "rejected_nonfinite", "stop_reason", "terms", "repeats_agree", "pareto", "command",
               "error"]


def _tol(optim) -> float:
    """The relative-decrease stop of a run (Algorithm 1: early_stop_rel_tol, old name tol; 0 when off)."""
    v = optim.get("early_stop_rel_tol")
    v = optim.get("tol") if v is None else v
    return float(v or 0.0)


def _fmt(v, digits=3):
    if v is None:
        return ""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if v == 0 or math.isnan(v):
            return f"{v:g}"
        return f"{v:.{digits}g}"
    return str(v)


def write_report(rows, info, base_import, out_dir, settings_path, cache_end=None):
    ok = [r for r in rows if "error" not in r]
    base = next((r for r in ok if r["name"] == "base"), None)
    # Times as ratios to the base run made just before each setting (same machine load), and those ratios
    # times the median base time over the whole sweep: the "normalized" times the plot and the Pareto front use.
    base_walls, med_wall = _normalize_times(ok)
    base_cpus = [r["pair_base_cpu_s"] for r in ok if r.get("pair_base_cpu_s")]
    med_cpu = statistics.median(base_cpus) if base_cpus else float("nan")
    front = pareto_front(ok, x="norm_wall_s")
    for r in ok:
        r["pareto"] = r["name"] in front
    noise = (f"The base, run {len(base_walls)} times across the sweep: wall {min(base_walls):.2f} / {med_wall:.2f} / "
             f"{max(base_walls):.2f} s (min / median / max), CPU {min(base_cpus):.2f} / {med_cpu:.2f} / "
             f"{max(base_cpus):.2f} s." if base_walls else "")
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "speed_accuracy.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in CSV_COLUMNS})
    lines = [
        "# Speed-accuracy study (issue 7)", "",
        f"Regenerate: `python3 scripts/study_speed_accuracy.py` (settings: `{os.path.relpath(settings_path, REPO)}`, "
        f"base: `experiments/study/experiment/study_base.yaml`). Raw numbers: `speed_accuracy.csv`; plot: "
        f"`pareto.png`.", "",
        f"{banner(info)}." + ("" if cache_end is None or _extension_stamp(cache_end) == _extension_stamp(info.get("build")) else
                               f" **The build changed during the sweep (to: {cache_end}); rerun it.**"), "",
        "**Time.** Each setting is one process, a Hydra multirun over its repeats. `wall` is the median over the "
        "repeats of run_morph's own clock (`metrics.json`: optimization, the per-iteration evaluation of the final "
        "state, the final rollout and metrics; not Python start-up). `CPU` is the process's user+system time "
        f"(`os.wait4`) minus an import-only process ({base_import['cpu_s']:.2f} s) and a near-empty job "
        f"({base_import.get('job_cpu_s', 0.0):.2f} s), per repeat. The machine was shared with other jobs, so "
        "every setting is paired with a base run made just before it: `x base` is the setting's wall time over "
        "that base run's, and `norm. wall` is that ratio times the median base wall time of the sweep, the time "
        f"the plot and the Pareto front use. {noise}", "",
        f"**Memory.** `peak RSS`: the setting's process's `ru_maxrss` (`os.wait4`); `above import` subtracts the "
        f"import-only process's {base_import['maxrss_mb']:.0f} MB.", "",
        "**Quality.** `IoU` and `loss` are the run's own (`metrics.json`: its mass rendering at its own grid against "
        "the analytic ring at ~128 px; its normalized grid-mass loss on its own grid, not comparable across grids "
        "or ppc). `ref IoU` and `ref loss` score every final state on one common reference (64-cell grid, ppc-4 "
        "ring target, 128-px masks): sparse particles (low ppc, coarse grids) show up there as holes. `ejected`: "
        "the mass fraction outside the analytic target shape. The starting disk at rest scores ref loss "
        f"{_fmt(base.get('start_ref_loss') if base else None)}, ref IoU {_fmt(base.get('start_ref_iou') if base else None)}, "
        f"ejected {_fmt(base.get('start_ref_ejected') if base else None)}. `*` marks the Pareto front of "
        "(norm. wall, ref IoU).", "",
        "| setting | axis | N | steps | ctrl | iters | conv | wall s | x base | norm. wall s | CPU s | CPU x base "
        "| peak RSS MB | above import MB | loss | IoU | ref loss | ref IoU | ejected |",
        "|---|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['name']} | {r['axis']} | failed: {r['error']} |" + " |" * 16)
            continue
        lines.append("| " + " | ".join([
            ("*" if r["pareto"] else "") + r["name"], r["axis"], _fmt(r["n_particles"]), _fmt(r["steps"]),
            _fmt(r["n_controls"]), _fmt(r["iterations"]), _fmt(r["converged"]), _fmt(r["wall_time_s"]),
            _fmt(r["wall_vs_base"], 2), _fmt(r["norm_wall_s"]), _fmt(r["cpu_s"]), _fmt(r["cpu_vs_base"], 2),
            _fmt(r["peak_rss_mb"], 4), _fmt(r["rss_above_import_mb"], 3), _fmt(r["loss"]), _fmt(r["iou"]),
            _fmt(r["ref_loss"]), _fmt(r["ref_iou"]), _fmt(r["ref_ejected"])]) + " |")
    bad = [r["name"] for r in ok if not r["repeats_agree"]]
    if bad:
        lines += ["", f"Repeats disagreed (CPU runs should be deterministic): {', '.join(bad)}."]
    lines += ["", "Each setting's command (add `run_name=r0,r1,r2` for repeats):", ""]
    lines += [f"- {r['name']}: `{r['command']}`" for r in rows]
    with open(os.path.join(out_dir, "speed_accuracy.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    plot(ok, front, info, os.path.join(out_dir, "pareto.png"))


def _normalize_times(rows) -> tuple:
    """Per row: wall and CPU time over its paired base run's (``wall_vs_base``, ``cpu_vs_base``) and those ratios
    times the median base time (``norm_wall_s``, ``norm_cpu_s``); returns the base walls and the median."""
    base_walls = [r["pair_base_wall_s"] for r in rows if r.get("pair_base_wall_s")]
    base_cpus = [r["pair_base_cpu_s"] for r in rows if r.get("pair_base_cpu_s")]
    med_wall = statistics.median(base_walls) if base_walls else float("nan")
    med_cpu = statistics.median(base_cpus) if base_cpus else float("nan")
    for r in rows:
        r["wall_vs_base"] = r["wall_time_s"] / r["pair_base_wall_s"]
        r["cpu_vs_base"] = r["cpu_s"] / r["pair_base_cpu_s"] if r["pair_base_cpu_s"] > 0 else float("nan")
        r["norm_wall_s"] = r["wall_vs_base"] * med_wall
        r["norm_cpu_s"] = r["cpu_vs_base"] * med_cpu
    return base_walls, med_wall


def write_scene_report(rows, info, spec, out_dir, settings_path, cache_end=None):
    """The report of a settings file with several scenes: per scene a table, times normalized to that scene's base
    and its own Pareto front of (norm. wall, ref IoU); ``<out_name>.{csv,md}`` and ``pareto_<out_name>.png``."""
    out_name, scenes = spec["out_name"], spec["scenes"]
    ok = [r for r in rows if "error" not in r]
    fronts, noise = {}, []
    for sc in scenes:
        mine = [r for r in ok if r.get("scene") == sc]
        if not mine:
            continue
        walls, med = _normalize_times(mine)
        fronts[sc] = pareto_front(mine, x="norm_wall_s")
        for r in mine:
            r["pareto"] = r["name"] in fronts[sc]
        if walls:
            noise.append(f"{sc}: {len(walls)} base runs, wall {min(walls):.2f} / {med:.2f} / {max(walls):.2f} s")
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, f"{out_name}.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in CSV_COLUMNS})
    build_note = ("" if cache_end is None or _extension_stamp(cache_end) == _extension_stamp(info.get("build"))
                  else f" **The build changed during the sweep (to: {cache_end}); rerun it.**")
    lines = [f"# {spec.get('title', out_name)}", "",
             f"Regenerate: `python3 scripts/study_speed_accuracy.py --settings {os.path.relpath(settings_path, REPO)}`"
             f". Raw numbers: `{out_name}.csv`; plot: `pareto_{out_name}.png`.", "",
             f"{banner(info)}.{build_note}", "", spec.get("description", "").strip(), "",
             "Times as in `speed_accuracy.md`: `wall` is run_morph's own clock (`metrics.json`), each setting paired "
             "with a base run of its scene made just before it; `x base` is the ratio to that run and `norm. wall` "
             "that ratio times the scene's median base wall time (min / median / max of the base runs: "
             + "; ".join(noise) + "). `CPU`: the run's user + system time (`os.wait4`, import and job start-up "
             "subtracted), one thread, far less disturbed by other jobs than the wall time. `ref IoU` / `ref ejected`: the final state scored on the common reference "
             "(64-cell grid, 128-px masks) against the scene's target. `terms`: the final loss terms, unweighted. "
             "`*`: on the scene's Pareto front of (norm. wall, ref IoU).", ""]
    for sc in scenes:
        mine = [r for r in rows if r.get("scene") == sc]
        if not mine:
            continue
        lines += [f"## {sc}: `{' '.join(scenes[sc])}`", "",
                  "| setting | axis | N | iters | stop | wall s | x base | norm. wall s | CPU s | CPU x base | loss "
                  "| IoU | ref IoU | ref ejected | terms |",
                  "|---|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
        for r in mine:
            if "error" in r:
                lines.append(f"| {r['name']} | {r['axis']} | failed: {r['error']} |" + " |" * 12)
                continue
            lines.append("| " + " | ".join([
                ("*" if r["pareto"] else "") + r["name"], r["axis"], _fmt(r["n_particles"]), _fmt(r["iterations"]),
                r.get("stop_reason", ""), _fmt(r["wall_time_s"]), _fmt(r["wall_vs_base"], 2),
                _fmt(r["norm_wall_s"]), _fmt(r["cpu_s"]), _fmt(r["cpu_vs_base"], 2), _fmt(r["loss"]),
                _fmt(r["iou"]), _fmt(r["ref_iou"]),
                _fmt(r["ref_ejected"]), r.get("terms", "")]) + " |")
        lines.append("")
    lines += ["Each setting's command:", ""] + [f"- {r['name']}: `{r['command']}`" for r in rows]
    with open(os.path.join(out_dir, f"{out_name}.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    plot_scenes(ok, fronts, info, spec, os.path.join(out_dir, f"pareto_{out_name}.png"))


def plot_scenes(rows, fronts, info, spec, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = [sc for sc in spec["scenes"] if sc in fronts]
    fig, axes = plt.subplots(1, len(scenes), figsize=(6.2 * len(scenes), 5.5), squeeze=False)
    markers = "osD^v<>pPhX*"
    for ax, sc in zip(axes[0], scenes):
        mine = [r for r in rows if r.get("scene") == sc]
        for k, axis in enumerate(dict.fromkeys(r["axis"] for r in mine)):
            pts = [r for r in mine if r["axis"] == axis]
            ax.scatter([r["norm_wall_s"] for r in pts], [1.0 - r["ref_iou"] for r in pts], s=55, label=axis,
                       marker=markers[k % len(markers)])
            for r in pts:
                ax.annotate(r["name"], (r["norm_wall_s"], 1.0 - r["ref_iou"]), fontsize=7, xytext=(3, 3),
                            textcoords="offset points")
        fr = sorted((r for r in mine if r["name"] in fronts[sc]), key=lambda r: r["norm_wall_s"])
        ax.step([r["norm_wall_s"] for r in fr], [1.0 - r["ref_iou"] for r in fr], "k--", lw=1, where="post",
                label="Pareto front")
        ax.set_xscale("log")
        ax.set_xlabel("wall time per run, s (paired, normalized to the scene's median base)")
        ax.set_ylabel("1 - IoU on the common 64-cell reference (lower is better)")
        ax.set_title(sc)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{spec.get('title', '')} ({info['cores']}-core CPU, torch {info['torch']}, 1 thread)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot(rows, front, info, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes_order = list(dict.fromkeys(r["axis"] for r in rows))
    markers = "osD^v<>pPhX*"
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(15, 6.5))
    for k, axis in enumerate(axes_order):
        pts = [r for r in rows if r["axis"] == axis]
        big = 140 if axis == "presets" else 55
        for ax, key in ((a1, "ref_iou"), (a2, "ref_loss")):
            ys = [1.0 - r[key] if key == "ref_iou" else r[key] for r in pts]
            ax.scatter([r["norm_wall_s"] for r in pts], ys, marker=markers[k % len(markers)], s=big, label=axis,
                       edgecolors="k" if axis == "presets" else "none")
            for r, y in zip(pts, ys):
                ax.annotate(r["name"], (r["norm_wall_s"], y), fontsize=7, xytext=(3, 3), textcoords="offset points")
    fr = sorted((r for r in rows if r["name"] in front), key=lambda r: r["norm_wall_s"])
    a1.step([r["norm_wall_s"] for r in fr], [1.0 - r["ref_iou"] for r in fr], "k--", lw=1, where="post",
            label="Pareto front")
    for ax, lab in ((a1, "1 - IoU on the common 64-cell reference (lower is better)"),
                    (a2, "grid-mass loss on the common 64-cell reference (lower is better)")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wall time per run, s (paired with a base run, normalized to the median base; 1 thread)")
        ax.set_ylabel(lab)
        ax.grid(True, which="both", alpha=0.3)
    a1.legend(fontsize=8)
    fig.suptitle(f"mpmtorch-morph disk -> ring: speed vs accuracy ({info['cores']}-core CPU, torch {info['torch']}, "
                 f"1 thread)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--settings", default=SETTINGS)
    ap.add_argument("--only", default="", help="comma-separated setting names or axes to (re)run")
    ap.add_argument("--repeats", type=int, default=None, help="override every setting's repeats")
    ap.add_argument("--runs-dir", default=None, help="where the runs go (default: the settings file's runs_dir)")
    ap.add_argument("--out", default=OUT_DIR)
    ap.add_argument("--report-only", action="store_true", help="rebuild the outputs from the cached results")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    info = machine_info()
    print(banner(info), flush=True)
    spec = OmegaConf.to_container(OmegaConf.load(args.settings), resolve=True)
    runs_dir = args.runs_dir or spec["runs_dir"]
    os.makedirs(runs_dir, exist_ok=True)
    cache_path = os.path.join(runs_dir, "results.json")
    cache = {}
    if os.path.exists(cache_path):
        with open(cache_path) as f:
            cache = json.load(f)
    base_import = cache.get("_import_baseline")
    only = {s.strip() for s in args.only.split(",") if s.strip()}
    todo = [] if args.report_only else [s for s in spec["settings"]
                                        if not only or s["name"] in only or s["axis"] in only]
    if todo:
        cache["_machine"] = info
    info = cache.get("_machine", info)
    if todo and base_import is None or (todo and not only):
        base_import = import_baseline(runs_dir)
        cache["_import_baseline"] = base_import
        print(f"import-only process: {base_import['cpu_s']:.2f} s CPU, {base_import['maxrss_mb']:.0f} MB peak RSS; "
              f"a near-empty job: {base_import['job_cpu_s']:.2f} s CPU", flush=True)
    score = reference_scorer(OmegaConf.create(spec["reference"]))
    t_all = time.perf_counter()
    for s in todo:
        reps = args.repeats or int(s.get("repeats", spec.get("default_repeats", 3)))
        t0 = time.perf_counter()
        row = run_setting(s, reps, runs_dir, base_import, score, scenes=spec.get("scenes"))
        cache[s["name"]] = row
        with open(cache_path, "w") as f:
            json.dump(cache, f, indent=1)
        if "error" in row:
            print(f"{s['name']:>18}: FAILED {row['error']}", flush=True)
        else:
            print(f"{s['name']:>18}: wall {row['wall_time_s']:7.2f} s  cpu {row['cpu_s']:7.2f} s  "
                  f"rss {row['peak_rss_mb']:6.0f} MB  iters {row['iterations']:3d}  loss {row['loss']:.4f}  "
                  f"ref loss {row['ref_loss']:.4f}  ref IoU {row['ref_iou']:.3f}  ejected {row['ref_ejected']:.3f}  "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
    if todo:
        print(f"sweep: {time.perf_counter() - t_all:.0f} s", flush=True)
        cache["_build_end"] = build_stamp()
        with open(cache_path, "w") as f:
            json.dump(cache, f, indent=1)
        if _extension_stamp(cache["_build_end"]) != _extension_stamp(info.get("build")):
            print(f"WARNING: the build changed during the sweep ({info.get('build')} -> {cache['_build_end']}); "
                  f"rerun it", flush=True)
    rows = [cache[s["name"]] for s in spec["settings"] if s["name"] in cache]
    if base_import is None:
        print("no results yet; run without --report-only first", file=sys.stderr)
        return 1
    if spec.get("scenes"):
        write_scene_report(rows, info, spec, args.out, args.settings, cache.get("_build_end"))
        print(f"wrote {os.path.relpath(args.out, REPO)}/{spec['out_name']}.csv, {spec['out_name']}.md, "
              f"pareto_{spec['out_name']}.png")
    else:
        write_report(rows, info, base_import, args.out, args.settings, cache.get("_build_end"))
        print(f"wrote {os.path.relpath(args.out, REPO)}/speed_accuracy.csv, speed_accuracy.md, pareto.png")
    return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
