"""Regenerate docs/gallery/: run the report's scenes (the named Hydra experiments) and picture them.

    python3 scripts/make_gallery.py                 # run every experiment at its documented size, then picture it
    python3 scripts/make_gallery.py --reuse         # picture finished runs under --runs (run only missing ones)
    python3 scripts/make_gallery.py --only fig3_expand fig6_heart_chain
    python3 scripts/make_gallery.py --jobs 3        # run three experiments at a time (each times its own command)

Each experiment runs as its documented command (``python3 -m mpmtorch.app.morph experiment=<name>``, or
``mpmtorch.app.simulate simulate_experiment=<name>``) plus ``output_root=<runs> overwrite=true
logging.tensorboard=false logging.progress=false logging.render_px=512``. Writes, per experiment,
``docs/gallery/<name>.png`` (initial | target | result, each ``PANEL_PX`` wide, in the views the experiment's
``logging.render`` names; a chained run shows every stage), ``<name>_frames.png`` for animated ones (a strip of
frames), the run's animation as ``<name>.gif`` and ``<name>.mp4`` (each at most ``MAX_ANIMATION_BYTES``), then
``docs/gallery/metrics.json`` and ``docs/gallery/README.md`` (a table of pictures, commands and measured metrics).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import math
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch
from omegaconf import OmegaConf
from PIL import Image, ImageSequence

from mpmtorch.pictures import metrics as shape_metrics
from mpmtorch.pictures import render
from mpmtorch import shapes as shp
from mpmtorch.app import build
from mpmtorch.app.pictures import PictureContext
from mpmtorch.shapes.pointcloud_io import load_particles

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PANEL_PX = 512  # pixels per picture side: 16 per cell on the 32-cell grid
STRIP_FRAMES = 6
STRIP_PX = 256  # pixels per frame of a strip
MAX_ANIMATION_BYTES = 3 * 2**20
RUN_OVERRIDES = ["overwrite=true", "logging.tensorboard=false", "logging.progress=false",
                 f"logging.render_px={PANEL_PX}"]


@dataclass
class Experiment:
    name: str
    app: str  # morph | simulate
    caption: str
    strip: bool = False  # also a strip of animation frames


EXPERIMENTS = [
    Experiment("fig1_topology", "morph", "topology change with mass ejection: a disk holding 1.56x the target's "
               "mass tears in two and ejects the excess (penalty grid)", strip=True),
    Experiment("fig2_set_F", "simulate", "F set to [[0.8, 0], [0.2, 0.8]]: the disk relaxes to its new rest shape",
               strip=True),
    Experiment("fig3_expand", "morph", "position loss: a disk expands to 1.4x, no gravity; red: each particle's F "
               "ellipse, green: its target point", strip=True),
    Experiment("fig3_jump", "morph", "position loss: a disk on the floor jumps 0.2 up under gravity; red: F "
               "ellipses, green: target points", strip=True),
    Experiment("fig4_genus2_to_4", "morph", "genus 2 -> genus 4 (grid-mass loss, equal areas; the target's holes "
               "open, white)"),
    Experiment("fig4_genus1_to_4", "morph", "genus 1 -> genus 4"),
    Experiment("fig4_genus2_to_0", "morph", "genus 2 -> genus 0 (the holes close)"),
    Experiment("fig5_star_unconverged", "morph", "genus 4 -> star, stopped after 3 iterations"),
    Experiment("fig5_star_converged", "morph", "genus 4 -> star, run to convergence (report §5.3: an iteration with "
               "no sufficient decrease): a sharper star, and what lies outside it is thinner; at 32 cells neither "
               "run detaches any mass (README: fig5's ejected mass)"),
    Experiment("fig6_heart_chain", "morph", "three chained optimizations toward the same split heart, each to "
               "convergence: too short, breaks apart, sustains", strip=True),
    Experiment("fig7_star_no_penalty", "morph", "genus-4 body (1.65x the star's mass) -> star, penalty grid off: the "
               "excess spreads thin around the star"),
    Experiment("fig7_star_penalty", "morph", "the same with the penalty grid on (x10): the excess is packed into the "
               "star"),
]


LONGEST_FIRST = ["fig6_heart_chain", "fig4_genus2_to_4", "fig5_star_converged", "fig4_genus1_to_4",
                 "fig4_genus2_to_0", "fig3_jump", "fig1_topology"]


def command(exp: Experiment) -> list[str]:
    group = "experiment" if exp.app == "morph" else "simulate_experiment"
    return ["python3", "-m", f"mpmtorch.app.{exp.app}", f"{group}={exp.name}"]


def run(exp: Experiment, runs: str):
    """The command's wall time in seconds, or None (and a message) if it failed."""
    cmd = [sys.executable] + command(exp)[1:] + [f"output_root={runs}"] + RUN_OVERRIDES
    print(f"make_gallery: running {exp.name}", flush=True)
    t0 = time.perf_counter()
    done = subprocess.run(cmd, cwd=REPO)
    if done.returncode != 0:
        print(f"make_gallery: {exp.name} failed (exit {done.returncode}); its row keeps its earlier entry", flush=True)
        return None
    return time.perf_counter() - t0


# --------------------------------------------------------------------------------------------------- pictures


def _stage_target(cfg, stage: int):
    target = cfg.target
    if stage >= 2 and len(cfg.chain_targets) >= stage - 1:
        target = OmegaConf.to_container(cfg.target, resolve=True)
        target["region"] = OmegaConf.to_container(OmegaConf.merge(target["region"], cfg.chain_targets[stage - 2]))
        target = OmegaConf.create(target)
    return target


def _stage_region(cfg, stage: int) -> shp.Shape:
    return build.target_region(_stage_target(cfg, stage))


def _gif_frames(path: str) -> list[np.ndarray]:
    """The GIF's frames, one per recorded step: the writer merges repeated frames into one of longer duration."""
    with Image.open(path) as im:
        frames = [(np.asarray(f.convert("RGB")), f.info.get("duration", 0) or 1) for f in ImageSequence.Iterator(im)]
    base = min(d for _, d in frames)
    return [a for a, d in frames for _ in range(max(1, round(d / base)))]


def _pick(frames: list, n: int) -> list:
    idx = sorted({round(i * (len(frames) - 1) / max(1, n - 1)) for i in range(n)})
    return [frames[i] for i in idx], idx


def _save(pic, path: str) -> None:
    # Mass renderings use few colours: a palette PNG is several times smaller than RGB.
    img = pic if isinstance(pic, Image.Image) else Image.fromarray(render.as_rgb_array(pic))
    img.convert("RGB").quantize(colors=64, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)


def _rest_shape(body: shp.Shape, F: np.ndarray, c) -> shp.Shape:
    """Where a body whose F is set to ``F`` comes to rest with no rotation: x -> c + (F F^T)^(-1/2) (x - c)."""
    w, q = np.linalg.eigh(F @ F.T)
    V = torch.from_numpy(q @ np.diag(np.sqrt(w)) @ q.T)  # (F F^T)^(1/2): a point p at rest came from c + V (p - c)
    cc = torch.tensor(c, dtype=torch.float64)
    inside = lambda p: body.contains(cc + (p - cc) @ V.T)  # noqa: E731
    xmin, ymin, xmax, ymax = body.bbox
    r = max(xmax - xmin, ymax - ymin) / float(np.sqrt(w.min()))
    return shp.Shape(inside, (0.0, 0.0), 2.0, (c[0] - r, c[1] - r, c[0] + r, c[1] + r), name="rest shape")


def _copy_animation(run_dir: str, out_dir: str, name: str) -> dict:
    """The run's animation as <name>.gif and <name>.mp4, each re-encoded with fewer frames if over the limit."""
    from mpmtorch.pictures import animation

    files = {}
    gif, mp4 = os.path.join(run_dir, "animation.gif"), os.path.join(run_dir, "animation.mp4")
    if not os.path.exists(gif):
        return files
    frames = _gif_frames(gif)
    fps = float(OmegaConf.load(os.path.join(run_dir, "config_resolved.yaml")).logging.fps)
    for ext, src, write in (("gif", gif, animation.write_gif), ("mp4", mp4, animation.write_mp4)):
        dst = os.path.join(out_dir, f"{name}.{ext}")
        if ext == "mp4" and not os.path.exists(src):
            if animation.mp4_available() is None:
                continue
            write(dst, frames, fps=fps)
        else:
            with open(src, "rb") as f_in, open(dst, "wb") as f_out:
                f_out.write(f_in.read())
        keep, size = frames, None
        while os.path.getsize(dst) > MAX_ANIMATION_BYTES:  # every other frame, then half the size
            if len(keep) > 20:
                keep, fps_now = keep[::2], fps / 2
            else:
                h, w = keep[0].shape[:2]
                size, fps_now = (w // 2, h // 2) if size is None else (size[0] // 2, size[1] // 2), fps
            write(dst, keep, fps=min(fps_now, animation.MAX_GIF_FPS), size=size)
        files[ext] = f"{name}.{ext}"
    return files


def picture_morph(exp: Experiment, run_dir: str, out_dir: str) -> dict:
    cfg = OmegaConf.load(os.path.join(run_dir, "config_resolved.yaml"))
    grid = build.make_grid(cfg.sim)
    initial = load_particles(os.path.join(run_dir, "initial.npz")).particles
    chain = int(cfg.chain)
    kinds = list(cfg.logging.render)
    ctx = []
    for s in range(1, chain + 1):
        tx, _, region = build.make_target_points(_stage_target(cfg, s), grid, torch.float64, int(cfg.seed),
                                                 body=initial)
        ctx.append(PictureContext(grid, region, PANEL_PX, rest_density=float(cfg.scene.density), render_kinds=kinds,
                                  target_x=tx))
    suffix = (lambda k: "") if len(kinds) == 1 else (lambda k: f" ({k})")  # noqa: E731
    images = ctx[0].views(initial.x, initial.mass, initial.F)
    labels = [f"initial{suffix(k)}" for k in kinds]
    for s in range(1, chain + 1):
        name = "final.npz" if s == chain else f"final_stage{s}.npz"
        final = load_particles(os.path.join(run_dir, name)).particles
        tag = f" {s}" if chain > 1 else ""
        images += [ctx[s - 1].target_frame()] + ctx[s - 1].views(final.x, final.mass, final.F)
        labels += [f"target{tag}"] + [f"result{tag}{suffix(k)}" for k in kinds]
    files = {"panel": f"{exp.name}.png"}
    _save(render.panel(images, labels), os.path.join(out_dir, files["panel"]))
    gif = os.path.join(run_dir, "animation.gif")
    if exp.strip and os.path.exists(gif):
        frames = _gif_frames(gif)
        every, steps = int(cfg.logging.frames_every), int(cfg.sim.steps)
        if chain == 1:
            picked, idx = _pick(frames, STRIP_FRAMES)
            labels = [f"step {min(i * every, steps)}" for i in idx]
        else:  # each stage's frames follow the previous stage's: show every stage's middle and end
            per = len(frames) // chain
            idx = [0] + [s * per + k for s in range(chain) for k in (per // 2, per - 1)]
            picked = [frames[i] for i in idx]
            labels = ["start"] + [f"stage {s + 1}, step {min(k * every, steps)}" for s in range(chain)
                                  for k in (per // 2, per - 1)]
        files["strip"] = f"{exp.name}_frames.png"
        _save(render.panel(picked, labels, height=STRIP_PX),
              os.path.join(out_dir, files["strip"]))
    files.update(_copy_animation(run_dir, out_dir, exp.name))
    m = json.load(open(os.path.join(run_dir, "metrics.json")))
    out = {k: m.get(k) for k in ("initial_loss", "loss", "iou", "ejected_mass_fraction", "ejected_density",
                                 "edge_width_cells", "mass_outside_target", "chamfer", "iterations", "converged",
                                 "stop_reason", "n_particles", "wall_time_s", "threads")}
    if chain > 1:
        out["stages"] = [{k: s.get(k) for k in ("initial_loss", "loss", "iou", "ejected_mass_fraction",
                                                 "ejected_density", "edge_width_cells", "iterations", "stop_reason")}
                         for s in m["stages"]]
    return {"files": files, "metrics": out}


def picture_simulate(exp: Experiment, run_dir: str, out_dir: str) -> dict:
    cfg = OmegaConf.load(os.path.join(run_dir, "config_resolved.yaml"))
    grid = build.make_grid(cfg.sim)
    initial = load_particles(os.path.join(run_dir, "initial.npz")).particles
    final = load_particles(os.path.join(run_dir, "final.npz")).particles
    body = build.make_shape(cfg.scene.body)
    F = np.asarray(list(cfg.set_F), dtype=np.float64).reshape(2, 2)
    rest = _rest_shape(body, F, [float(v) for v in cfg.scene.body.center])
    ctx = PictureContext(grid, rest, PANEL_PX, rest_density=float(cfg.scene.density))
    images = [ctx.mass_frame(initial.x, initial.mass), ctx.target_frame(), ctx.mass_frame(final.x, final.mass)]
    files = {"panel": f"{exp.name}.png"}
    _save(render.panel(images, ["initial", "predicted rest", "result"]), os.path.join(out_dir, files["panel"]))
    fr = np.load(os.path.join(run_dir, "frames.npz"))
    frames, idx = _pick(list(fr["x"]), STRIP_FRAMES)
    pics = [ctx.mass_frame(torch.from_numpy(x), initial.mass) for x in frames]
    files["strip"] = f"{exp.name}_frames.png"
    _save(render.panel(pics, [f"step {int(fr['steps'][i])}" for i in idx], height=STRIP_PX),
          os.path.join(out_dir, files["strip"]))
    files.update(_copy_animation(run_dir, out_dir, exp.name))
    m = json.load(open(os.path.join(run_dir, "metrics.json")))
    fm = ctx.shape_metrics(final.x, final.mass, shp.sample_points(rest, grid.dx, ppc=4))
    # Each particle's predicted rest position, x0 -> c + (F F^T)^(-1/2) (x0 - c) about the centre of mass.
    w, q = np.linalg.eigh(F @ F.T)
    x0, m0 = initial.x.numpy(), initial.mass.numpy()
    c = (m0[:, None] * x0).sum(0) / m0.sum()
    predicted = c + (x0 - c) @ (q @ np.diag(w ** -0.5) @ q.T).T
    rms = float(np.sqrt(((final.x.numpy() - predicted) ** 2).sum(1).mean()))
    out = {"iou": fm["iou"], "steps": m["steps"], "n_particles": m["n_particles"], "wall_time_s": m["wall_time_s"],
           "threads": m.get("threads"), "ms_per_step": m["ms_per_step"], "rms_to_rest": rms, "dx": grid.dx,
           "ejected_mass_fraction": shape_metrics.ejected_fraction(final.x, final.mass, rest)}
    return {"files": files, "metrics": out}


# --------------------------------------------------------------------------------------------------- report


def _fmt(v, digits=3):
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if v == 0 or 1e-3 <= abs(v) < 1e4:
        return f"{v:.{digits}g}"
    return f"{v:.2e}"


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    return f"{os.cpu_count()}-core CPU ({cpu}), torch {torch.__version__}, {platform.system()}"


def _threads(entries: dict) -> str:
    counts = sorted({e["metrics"].get("threads") for e in entries.values()} - {None})
    return "/".join(str(c) for c in counts) or "?"


def _jobs(entries: dict) -> str:
    counts = sorted({e.get("jobs") or 1 for e in entries.values()})
    return "/".join(str(c) for c in counts)


def _stop(m: dict) -> str:
    if "stages" in m:
        return "<br>".join(f"{st.get('iterations')}, {st.get('stop_reason') or '?'}" for st in m["stages"])
    if m.get("iterations") is not None:
        return f"{m['iterations']}, {m.get('stop_reason') or '?'}"
    return f"{m.get('steps')} steps"


def table_lines(entries: dict, prefix: str = "") -> list[str]:
    """The gallery's explanation and table; ``prefix`` goes before every picture path (``docs/gallery/`` for the
    top README)."""
    lines = [
        "Regenerate everything here (runs every experiment, then pictures it; the commands' wall times below add up "
        f"to {math.ceil(sum(e['command_wall_s'] or 0 for e in entries.values()) / 60)} minutes, run "
        f"{_jobs(entries)} at a time on the machine below):",
        "",
        "    python3 scripts/make_gallery.py --jobs 3",
        "",
        f"Machine: {machine()}, {_threads(entries)} torch threads. Times measured on a loaded machine: the 2 cores "
        "were shared with other people's jobs (load average ~20) and with up to 6 of these runs at once, so they are "
        "3-10x those of an idle machine and say little about speed; compare iterations instead. Every run: 32-cell "
        "grid, "
        "float64 (morphs: Algorithm 1); each command as listed, plus `output_root=outputs/gallery overwrite=true "
        f"logging.tensorboard=false logging.progress=false logging.render_px={PANEL_PX}`. Each experiment's YAML "
        "(mpmtorch/configs/experiment/, simulate_experiment/) names its full-quality knob. Each scene's animation: "
        "`<name>.gif` and `<name>.mp4` here.",
        "",
        "Mass renderings: white empty, blue < 0.3, green < 0.8, red >= 0.8 of the rest density; the target is black. "
        "Ellipse and point views (fig3): each particle red (as the ellipse its F makes of a circle), its target "
        "point green. **IoU**: the result's mask (rendered density >= 0.5 of the *rest* density) against the "
        "target, so a body that ends expanded (fig3_expand, fig2) or packed denser than at rest (fig7_star_penalty) "
        "scores lower than its outline deserves; **ejected**: the fraction of the mass whose particles lie outside "
        "the target shape (a body not yet in shape counts: see fig5's ejected mass below; metrics.json's "
        "`detached_mass_fraction` counts only mass cut off from the body), and **ej. density** the mass-weighted "
        "mean density at those particles (over the rest density: low when that mass is spread thin); **edge**: the width, in cells, of the band near the "
        "target's boundary where the density is between 0.1 and 0.9 of the rest density (area over boundary "
        "length: smaller is a sharper outline); **outside**: the fraction of the grid mass on nodes where the "
        "target is empty (grid-mass runs). **stop**: iterations and the rule that ended the run: `converged` (the "
        "report's §5.3: a whole temporal iteration with no sufficient decrease), `max_iterations`, `early_stop`. "
        "Losses are in each run's own units: compare within a row. Wall time: the whole command, start-up and "
        "pictures included; * marks the run's own time from its metrics.json (the run was made outside this "
        "script's timer, with the same command and overrides).",
        "",
        "| picture | experiment and command | loss (initial -> final) | IoU | ejected | ej. density | edge | outside "
        "| stop | wall s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, e in entries.items():
        m = e["metrics"]
        pics = f"![{name}]({prefix}{e['files']['panel']})"
        if "strip" in e["files"]:
            pics += f"<br>![{name} frames]({prefix}{e['files']['strip']})"
        anim = " ".join(f"[{ext}]({prefix}{e['files'][ext]})" for ext in ("gif", "mp4") if ext in e["files"])
        if anim:
            pics += f"<br>animation: {anim}"
        if "stages" in m:
            loss = "<br>".join(f"stage {i + 1}: {_fmt(st['initial_loss'])} -> {_fmt(st['loss'])}"
                               for i, st in enumerate(m["stages"]))
        elif "loss" in m:
            loss = f"{_fmt(m['initial_loss'])} -> {_fmt(m['loss'])}"
        else:
            loss = f"rms distance to the predicted rest shape: {_fmt(m['rms_to_rest'] / m['dx'])} dx"
        lines.append(f"| {pics} | **{name}**: {e['caption']}<br>`{e['command']}` | {loss} | {_fmt(m.get('iou'))} | "
                     f"{_fmt(m.get('ejected_mass_fraction'))} | {_fmt(m.get('ejected_density'))} | "
                     f"{_fmt(m.get('edge_width_cells'))} | {_fmt(m.get('mass_outside_target'))} | {_stop(m)} | "
                     f"{_fmt(e['command_wall_s'])}{'*' if e.get('wall_source') == 'run' else ''} |")
    return lines


def write_readme(entries: dict, out_dir: str) -> None:
    with open(os.path.join(out_dir, "README.md"), "w") as f:
        f.write("\n".join(["# Gallery: the report's scenes", ""] + table_lines(entries)) + "\n")


TOP_SECTION = "## Gallery: the report's scenes"


def update_top_readme(entries: dict, out_dir: str) -> None:
    """Replace the gallery section of the repository's README.md (up to the next section) with the same table."""
    path = os.path.join(REPO, "README.md")
    if os.path.abspath(out_dir) != os.path.join(REPO, "docs", "gallery") or not os.path.exists(path):
        return
    text = open(path).read()
    start = text.find(TOP_SECTION)
    if start < 0:
        return
    end = text.find("\n## ", start + len(TOP_SECTION))
    end = len(text) if end < 0 else end + 1
    intro = ["Each scene is a named Hydra experiment (`mpmtorch/configs/experiment/fig*.yaml`, "
             "`mpmtorch/configs/simulate_experiment/fig2_set_F.yaml`); its YAML names the knob for the full-quality "
             "version. This section and docs/gallery/ are written by `scripts/make_gallery.py` (`--reuse` pictures "
             "existing runs under outputs/gallery).", ""]
    body = "\n".join([TOP_SECTION, ""] + intro + table_lines(entries, "docs/gallery/")) + "\n\n"
    with open(path, "w") as f:
        f.write(text[:start] + body + text[end:])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default=os.path.join(REPO, "outputs", "gallery"), help="where the runs go")
    ap.add_argument("--out", default=os.path.join(REPO, "docs", "gallery"), help="where the pictures go")
    ap.add_argument("--reuse", action="store_true", help="reuse finished runs (a metrics.json) under --runs")
    ap.add_argument("--only", nargs="*", help="experiment names (default: all)")
    ap.add_argument("--jobs", type=int, default=1, help="experiments run at a time (default 1)")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    known = {e.name: e for e in EXPERIMENTS}
    bad = [n for n in (args.only or []) if n not in known]
    if bad:
        raise SystemExit(f"make_gallery: unknown experiments {bad}; known: {list(known)}")
    metrics_path = os.path.join(args.out, "metrics.json")
    # Earlier entries keep their measured command times when their runs are reused or not rerun.
    entries = json.load(open(metrics_path)) if (args.only or args.reuse) and os.path.exists(metrics_path) else {}
    chosen = [e for e in EXPERIMENTS if not args.only or e.name in args.only]
    todo = [e for e in chosen if not (args.reuse and os.path.exists(os.path.join(args.runs, e.name, "metrics.json")))]
    # The longest runs first, so that parallel jobs end together.
    todo.sort(key=lambda e: LONGEST_FIRST.index(e.name) if e.name in LONGEST_FIRST else len(LONGEST_FIRST))
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        walls = dict(zip([e.name for e in todo], pool.map(lambda e: run(e, args.runs), todo)))
    for exp in chosen:
        run_dir = os.path.join(args.runs, exp.name)
        wall = walls.get(exp.name)
        if not os.path.exists(os.path.join(run_dir, "metrics.json")):
            print(f"make_gallery: {exp.name}: no finished run in {run_dir}; skipped", flush=True)
            continue
        picture = picture_morph if exp.app == "morph" else picture_simulate
        entry = picture(exp, run_dir, args.out)
        old = entries.get(exp.name, {})
        wall_source = "command" if wall is not None else old.get("wall_source", "command")
        if wall is None and old.get("command_wall_s") is None:  # a run made outside this script: its own time
            wall, wall_source = entry["metrics"].get("wall_time_s"), "run"
        entry.update({"caption": exp.caption, "command": " ".join(command(exp)),
                      "command_wall_s": wall if wall is not None else old.get("command_wall_s"), "machine": machine(),
                      "jobs": max(1, args.jobs) if walls.get(exp.name) is not None else old.get("jobs"),
                      "wall_source": wall_source})
        entries[exp.name] = entry
        print(f"make_gallery: {exp.name}: {json.dumps(entry['metrics'])}", flush=True)
    entries = {e.name: entries[e.name] for e in EXPERIMENTS if e.name in entries}
    with open(metrics_path, "w") as f:
        json.dump(entries, f, indent=2)
    write_readme(entries, args.out)
    update_top_readme(entries, args.out)


if __name__ == "__main__":
    main()
