"""Regenerate the 3D morphs of docs/gallery3d/: run the named 3D experiments and picture them.

    python3 scripts/make_gallery3d.py                # run every 3D experiment at its documented size, then picture it
    python3 scripts/make_gallery3d.py --reuse        # picture finished runs under --runs (run only missing ones)
    python3 scripts/make_gallery3d.py --only sphere_to_torus3d

Each experiment runs as its documented command (``python3 -m mpmtorch.app.morph experiment=<name>``) plus
``RUN_OVERRIDES``, timed as a whole (start-up and pictures included). Writes, per experiment, into docs/gallery3d/:
``<name>.png`` (rows: the initial body's three projected-density views, the result's, the result as lit points, the
target's), the run's animation (``<name>.gif``: every frame the three density views and the lit points) and the final
state's turntable (``<name>_turntable.gif``); then ``runs.json`` and the table between the markers of
docs/gallery3d/README.md (commands, wall times, metrics).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time

import numpy as np
import torch
from omegaconf import OmegaConf

from mpmtorch.app import build
from mpmtorch.app.pictures3d import PictureContext3D, stack_rows
from mpmtorch.pictures import render
from mpmtorch.shapes.pointcloud_io import load_particles

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(REPO, "docs", "gallery3d")
PANEL_PX = 160  # pixels per view
RUN_OVERRIDES = ["overwrite=true", "logging.tensorboard=false", "logging.progress=false",
                 f"logging.render_px={PANEL_PX}", "logging.mp4=false", "sim.threads=1"]
EXPERIMENTS = {
    "sphere_to_torus3d": "genus 0 -> 1: a sphere opens into a standing torus of about its volume",
    "sphere_split3d": "one body -> two: a sphere tears into two half-spheres 0.16 apart (penalty grid)",
    "sphere_to_blob3d": "a target from the mesh file shipped with mpmtorch (mpmtorch/data/blob.ply): ears and snout",
}
BEGIN, END = "<!-- runs: begin (scripts/make_gallery3d.py) -->", "<!-- runs: end -->"


def command(name: str) -> list[str]:
    return [sys.executable, "-m", "mpmtorch.app.morph", f"experiment={name}"]


def run(name: str, runs: str) -> float:
    """Run experiment ``name`` into ``runs/<name>``; returns the command's wall time (s)."""
    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    subprocess.run(command(name) + RUN_OVERRIDES + [f"output_root={runs}"], check=True, env=env, cwd=REPO)
    return time.perf_counter() - t0


def picture(name: str, run_dir: str) -> dict:
    cfg = OmegaConf.load(os.path.join(run_dir, "config_resolved.yaml"))
    grid = build.make_grid(cfg.sim)
    region = build.target_region(cfg.target)
    tx, tm, _ = build.make_target_points(cfg.target, grid, torch.float64, int(cfg.seed))
    ctx = PictureContext3D(grid, region, PANEL_PX, int(cfg.sim.order), "compiled",
                           rest_density=float(cfg.scene.density), render_kinds=("mass", "points"), target_x=tx,
                           target_mass=tm)
    start = load_particles(os.path.join(run_dir, "initial.npz")).particles
    end = load_particles(os.path.join(run_dir, "final.npz")).particles
    rows = [ctx.row(start.x, start.mass, "mass", "initial "), ctx.row(end.x, end.mass, "mass", "result "),
            ctx.row(end.x, end.mass, "points", "result "), ctx.target_frame()]
    render.save_png(stack_rows(rows), os.path.join(OUT, f"{name}.png"))
    shutil.copyfile(os.path.join(run_dir, "animation.gif"), os.path.join(OUT, f"{name}.gif"))
    shutil.copyfile(os.path.join(run_dir, "final_turntable.gif"), os.path.join(OUT, f"{name}_turntable.gif"))
    with open(os.path.join(run_dir, "metrics.json")) as f:
        return json.load(f)


def _fmt(v, digits=3) -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{digits}g}"


def table(entries: dict) -> list[str]:
    lines = ["| experiment | command | wall time | particles | iterations (stop) | loss | IoU (voxels) | ejected | "
             "outside |", "|---|---|---|---|---|---|---|---|---|"]
    for name, e in entries.items():
        m = e["metrics"]
        lines.append(
            f"| [{name}]({name}.png) ([animation]({name}.gif), [turntable]({name}_turntable.gif)): "
            f"{EXPERIMENTS[name]} | `python3 -m mpmtorch.app.morph experiment={name}` | {e['wall_s']:.0f} s | "
            f"{m['n_particles']:,} | {m['iterations']} ({m['stop_reason']}) | {_fmt(m['initial_loss'])} -> "
            f"{_fmt(m['loss'])} | {_fmt(m['iou'])} | {_fmt(100 * m['ejected_mass_fraction'], 2)}% | "
            f"{_fmt(100 * m['mass_outside_target'], 2)}% |")
    return lines


def write_readme(entries: dict, load: str) -> None:
    path = os.path.join(OUT, "README.md")
    text = open(path).read()
    block = "\n".join([BEGIN, "", f"Machine: {platform.machine()} CPU, {os.cpu_count()} cores, torch "
                       f"{torch.__version__}, one torch thread per run, runs one at a time; load average at the "
                       f"start: {load}. Each command as listed plus `{' '.join(RUN_OVERRIDES)}`.", ""]
                      + table(entries) + ["", END])
    if BEGIN in text:
        text = text[:text.index(BEGIN)] + block + text[text.index(END) + len(END):]
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    with open(path, "w") as f:
        f.write(text)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default=os.path.join(REPO, "outputs", "gallery3d"))
    ap.add_argument("--reuse", action="store_true", help="picture finished runs; run only missing ones")
    ap.add_argument("--only", nargs="*", default=None)
    args = ap.parse_args(argv)
    names = args.only or list(EXPERIMENTS)
    path = os.path.join(OUT, "runs.json")
    saved = json.load(open(path)) if os.path.exists(path) else {}
    entries, load = saved.get("runs", {}), saved.get("load", "")
    for name in names:
        run_dir = os.path.join(args.runs, name)
        wall = entries.get(name, {}).get("wall_s")
        if not (args.reuse and wall is not None and os.path.exists(os.path.join(run_dir, "metrics.json"))):
            load = ", ".join(f"{v:.1f}" for v in os.getloadavg())  # the load the runs start under
            wall = run(name, args.runs)
        metrics = picture(name, run_dir)
        entries[name] = {"wall_s": wall, "metrics": {k: v for k, v in metrics.items() if k != "stages"}}
    entries = {n: entries[n] for n in EXPERIMENTS if n in entries}
    with open(path, "w") as f:
        json.dump({"load": load, "runs": entries}, f, indent=1)
    write_readme(entries, load)


if __name__ == "__main__":
    main()
