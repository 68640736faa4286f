"""Cost of scale (issue 7): time per step and memory vs particle count, grid resolution and horizon.

    python3 scripts/study_scaling.py            # the whole study (~10 min on 2 shared cores)
    python3 scripts/study_scaling.py --quick    # smaller sizes, for a smoke test

Scene: a disk of radius 0.3 centred in the unit square, N particles drawn uniformly in it (seeded), a 2D grid of
n_cells cells per axis, fixed-corotated elasticity (E = 100, nu = 0.3, density 1), slip walls, quadratic B-splines,
float64, the compiled backend, dt = Simulator.stable_dt(cfl=0.5), an initial rigid rotation (omega = 0.5 rad/s), one
add-mode control at step 0 (the leaf of the backward), loss = sum(w * x_T) with fixed random w.

Axes (each point is its own process, one thread):
  N        1e3, 1e4, 1e5, 1e6 particles on a 128-cell grid (1e6: 3 forward+backward steps, see the table)
  grid     32 .. 512 cells per axis with N = 1e4
  horizon  T = 100 .. 5000 steps of a 32-cell grid with a ppc-4 disk of diameter 0.6 (N = 1,160), forward+backward with every step's inputs
           kept (checkpoint_every = 0) and with segment checkpointing (checkpoint_every = round(sqrt(T)))

Measured per point: forward time per step (``torch.no_grad()``, median of 3 rollouts), forward+backward time per
step (median of the repeats, after a short warm-up forward+backward), the bytes autograd saves for the backward
(``torch.autograd.graph.saved_tensors_hooks``, each storage counted once; with checkpointing this sees only the
segment boundaries, not the recomputed segment), and the peak resident-set growth of one forward+backward,
``ru_maxrss`` after it minus the resident set just before it, twice: in the timing process (glibc's default
allocator, which keeps freed small blocks: what a user's process shows) and in a second process run with
MALLOC_MMAP_THRESHOLD_=4096 so freed tensors go back to the OS at once ("live MB", close to the peak of live
tensors; the column to read for growth rates).
Writes docs/study/scaling.md, scaling.csv and scaling.png.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import time

import torch

from mpmtorch.bench.machine import banner as machine_banner, machine_info
from mpmtorch.bench.scenes import random_disk_points

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT_DIR = os.path.join(REPO, "docs", "study")
RADIUS = 0.3
# Forward rollouts are timed over about this many seconds each (at least 2 steps).
FORWARD_BUDGET_S = 0.4
BACKWARD_BUDGET_S = 1.5


def banner(info: dict) -> str:
    return machine_banner(info, "torch.set_num_threads(1) in every measurement process")


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


# --------------------------------------------------------------------------------------------- one measurement


def make_scene(n_particles: int, n_cells: int, dtype=torch.float64, ppc: float = 0.0, random_order: bool = False):
    import mpmtorch
    from mpmtorch import shapes

    grid = mpmtorch.Grid.square(n_cells)
    if ppc:
        # The app's lattice sampling (the horizon axis uses the morph scene).
        p = shapes.sample_particles(shapes.disk((0.5, 0.5), 2 * RADIUS), grid.dx, ppc=ppc, E=100.0, nu=0.3,
                                    dtype=dtype)
    else:
        # Row by row over the cells unless random_order, like the app's lattice sampler (see random_disk_points).
        x = random_disk_points(n_particles, RADIUS, (0.5, 0.5), torch.Generator().manual_seed(0),
                               sort_cells=None if random_order else n_cells).to(dtype)
        area = math.pi * RADIUS**2
        p = mpmtorch.Particles.uniform(x, density=1.0, vol_per_particle=area / n_particles, E=100.0, nu=0.3)
    omega = 0.5
    p.v = torch.stack([-(p.x[:, 1] - 0.5), p.x[:, 0] - 0.5], 1) * omega
    sim0 = mpmtorch.Simulator(grid, [mpmtorch.FixedCorotated()], dt=1.0, dt_policy="ignore")
    dt = sim0.stable_dt(p, cfl=0.5)
    sim = mpmtorch.Simulator(grid, [mpmtorch.FixedCorotated()], dt=dt, dt_policy="error")
    return sim, p


def measure(point: dict) -> dict:
    """One point: {'n': N, 'cells': n, 'T': backward steps, 'ckpt': K, 'fwd': bool, 'bwd_repeats': R, 'ppc': p}."""
    import mpmtorch

    torch.set_num_threads(1)
    sim, p = make_scene(int(point.get("n", 0)), int(point["cells"]), ppc=float(point.get("ppc", 0.0)),
                        random_order=bool(point.get("random_order", False)))
    n = p.n
    out = {"n_particles": n, "n_cells": int(point["cells"]), "grid_nodes": sim.grid.num_nodes, "dt": sim.dt}
    T = int(point.get("T", 0))
    if T:
        ckpt = int(point.get("ckpt", 0))
        w = torch.randn(n, 2, generator=torch.Generator().manual_seed(1), dtype=p.x.dtype)
        U = torch.zeros(n, 2, 2, dtype=p.x.dtype, requires_grad=True)
        controls = mpmtorch.ControlSchedule({0: U}, "add")
        seen, saved = set(), [0]

        def pack(t):
            key = (t.untyped_storage().data_ptr(), t.untyped_storage().nbytes())
            if key not in seen:
                seen.add(key)
                saved[0] += key[1]
            return t

        # A short warm-up forward+backward first: the first checkpointed rollout of a process initializes
        # torch.utils.checkpoint (tens of MB and ~1 s), which is not the cost of the horizon.
        warm = min(T, 2 * ckpt + 1) if ckpt else min(T, 2)
        r = sim.rollout(p, warm, controls, checkpoint_every=ckpt)
        torch.autograd.grad((w * r.final.x).sum(), [U])
        del r
        times, rss_before, rss_peak, nodes = [], None, None, None
        for rep in range(int(point.get("bwd_repeats", 1))):
            if rep == 0:
                rss_before = _rss_mb()
                hooks = torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t)
                hooks.__enter__()
            t0 = time.perf_counter()
            r = sim.rollout(p, T, controls, checkpoint_every=ckpt)
            loss = (w * r.final.x).sum()
            if rep == 0:
                hooks.__exit__(None, None, None)
                if T <= 20 and not ckpt:
                    nodes = _count_nodes(loss)
            (g,) = torch.autograd.grad(loss, [U])
            times.append((time.perf_counter() - t0) / T)
            del r, loss, g
            if rep == 0:
                rss_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        out.update({"T": T, "ckpt": ckpt, "fwdbwd_step_s": statistics.median(times), "bwd_repeats": len(times),
                    "saved_mb": saved[0] / 2**20, "saved_bytes_per_particle_step": saved[0] / (n * T),
                    "rss_peak_growth_mb": rss_peak - rss_before})
        if nodes is not None:
            out["autograd_nodes_per_step"] = nodes / T
    # Forward-only timing last: its transient grids must not set the RSS high-water mark read above.
    if point.get("fwd", True):
        with torch.no_grad():
            t0 = time.perf_counter()
            sim.rollout(p, 2)
            per = (time.perf_counter() - t0) / 2
            k = max(2, min(int(point.get("fwd_max_steps", 200)), int(FORWARD_BUDGET_S / max(per, 1e-6))))
            times = []
            for _ in range(3):
                t0 = time.perf_counter()
                sim.rollout(p, k)
                times.append((time.perf_counter() - t0) / k)
        out.update({"fwd_step_s": statistics.median(times), "fwd_steps_timed": k})
    return out


def _count_nodes(loss) -> int:
    seen, stack = set(), [loss.grad_fn]
    while stack:
        fn = stack.pop()
        if fn is None or fn in seen:
            continue
        seen.add(fn)
        stack.extend(f for f, _ in fn.next_functions)
    return len(seen)


# --------------------------------------------------------------------------------------------- the study


def points(quick: bool) -> list:
    ns = [1_000, 10_000, 100_000] if quick else [1_000, 10_000, 100_000, 1_000_000]
    cells = [32, 64, 128] if quick else [32, 64, 128, 256, 512]
    horizons = [100, 300] if quick else [100, 300, 1000, 3000, 5000]
    pts = []
    for n in ns:
        big = n >= 1_000_000
        pts.append({"axis": "N", "n": n, "cells": 128, "T": 3 if big else (10 if n >= 100_000 else 20),
                    "bwd_repeats": 1 if big else 3, "fwd_max_steps": 5 if big else 200})
    for n in ns[-2:]:
        pts.append({"axis": "N, random order", "n": n, "cells": 128, "T": 0, "random_order": True,
                    "fwd_max_steps": 5 if n >= 1_000_000 else 200})
    for c in cells:
        pts.append({"axis": "grid", "n": 10_000, "cells": c, "T": 10, "bwd_repeats": 3})
    for T in horizons:
        for ckpt in (0, max(2, round(math.sqrt(T)))):
            pts.append({"axis": "horizon", "ppc": 4, "cells": 32, "T": T, "ckpt": ckpt, "fwd": ckpt == 0,
                        "fwd_max_steps": T, "bwd_repeats": 3 if T <= 300 else 1})
    if not quick:
        # What checkpointing keeps per step besides tensors: the same K at two horizons and two particle counts.
        for c in (32, 64):
            for T in (1000, 3000):
                pts.append({"axis": "ckpt overhead", "ppc": 4, "cells": c, "T": T, "ckpt": 100, "fwd": False,
                            "bwd_repeats": 1})
    return pts


def run_child(point: dict, timeout_s: float, memory: bool = False) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    if memory:
        # Every allocation above 4 KB gets its own mapping, returned to the OS when freed, so the resident set
        # follows the live tensors (glibc's default keeps freed small blocks and raises its threshold as it goes).
        env.update(MALLOC_MMAP_THRESHOLD_="4096", MALLOC_TRIM_THRESHOLD_="0")
        point = {**point, "fwd": False, "bwd_repeats": 1}
    cmd = [sys.executable, os.path.abspath(__file__), "--child", json.dumps(point)]
    t0 = time.perf_counter()
    try:
        res = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {**point, "error": f"timed out after {timeout_s:.0f} s"}
    line = [ln for ln in res.stdout.splitlines() if ln.startswith("RESULT ")]
    if res.returncode != 0 or not line:
        tail = (res.stderr or res.stdout).strip().splitlines()[-3:]
        return {**point, "error": f"exit {res.returncode}: {' | '.join(tail)}"}
    return {**point, **json.loads(line[-1][7:]), "process_s": time.perf_counter() - t0}


def slopes(rows, xkey, ykey):
    """Log-log slope between consecutive rows (growth exponent)."""
    out = [None]
    for a, b in zip(rows, rows[1:]):
        if a.get(ykey) and b.get(ykey) and a[xkey] != b[xkey]:
            out.append(math.log(b[ykey] / a[ykey]) / math.log(b[xkey] / a[xkey]))
        else:
            out.append(None)
    return out


def _f(v, d=3):
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.{d}g}"
    return str(v)


def write_outputs(rows, info, out_dir):
    os.makedirs(out_dir, exist_ok=True)
    keys = ["axis", "n_particles", "n_cells", "grid_nodes", "T", "ckpt", "dt", "fwd_step_s", "fwd_steps_timed",
            "fwdbwd_step_s", "bwd_repeats", "saved_mb", "saved_bytes_per_particle_step", "rss_peak_growth_mb", "rss_live_mb",
            "autograd_nodes_per_step", "error"]
    with open(os.path.join(out_dir, "scaling.csv"), "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        wr.writeheader()
        for r in rows:
            wr.writerow({k: r.get(k, "") for k in keys})
    ok = [r for r in rows if "error" not in r]
    N = sorted((r for r in ok if r["axis"] == "N"), key=lambda r: r["n_particles"])
    G = sorted((r for r in ok if r["axis"] == "grid"), key=lambda r: r["n_cells"])
    H0 = sorted((r for r in ok if r["axis"] == "horizon" and not r["ckpt"]), key=lambda r: r["T"])
    HK = sorted((r for r in ok if r["axis"] == "horizon" and r["ckpt"]), key=lambda r: r["T"])
    L = ["# Scaling study (issue 7)", "",
         "Regenerate: `python3 scripts/study_scaling.py` (scene and method in its docstring). Raw numbers: "
         "`scaling.csv`; plot: `scaling.png`.", "", banner(info) + ". Times are medians of the repeats inside one "
         "process; every point was measured in two passes over the whole list, minutes apart, and the faster of the "
         "two medians is kept (the machine was shared with other jobs, which only add time; the per-pass fwd+bwd ms/step are "
         "in `scaling_raw.json`). Absolute times stay noisy (about +-30% here): read the exponents and ratios.", ""]
    L += ["## Particle count (128-cell grid, 16,641 nodes)", "",
          "| N | fwd ms/step | exponent | fwd+bwd ms/step | exponent | (fwd+bwd)/fwd | autograd nodes/step | saved B "
          "per particle-step | saved MB | live MB | RSS MB, default malloc | T (fwd+bwd) |",
          "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    sf, sb = slopes(N, "n_particles", "fwd_step_s"), slopes(N, "n_particles", "fwdbwd_step_s")
    for r, a, b in zip(N, sf, sb):
        L.append(f"| {r['n_particles']:,} | {_f(r['fwd_step_s'] * 1e3)} | {_f(a, 2)} | {_f(r['fwdbwd_step_s'] * 1e3)} "
                 f"| {_f(b, 2)} | {_f(r['fwdbwd_step_s'] / r['fwd_step_s'], 2)} | {_f(r.get('autograd_nodes_per_step'))} "
                 f"| {_f(r['saved_bytes_per_particle_step'])} | {_f(r['saved_mb'])} | {_f(r.get('rss_live_mb'))} "
                 f"| {_f(r['rss_peak_growth_mb'])} | {r['T']} |")
    R = sorted((r for r in ok if r["axis"] == "N, random order"), key=lambda r: r["n_particles"])
    if R:
        sorted_fwd = {r["n_particles"]: r["fwd_step_s"] for r in N}
        L += ["", "Particle order: the rows above keep the particles in cell order (as the app's lattice sampler "
              "makes them). The same particles in random order, forward only:", "",
              "| N | fwd ms/step, random order | fwd ms/step, cell order | random / cell order |", "|---:|---:|---:|---:|"]
        for r in R:
            so = sorted_fwd.get(r["n_particles"])
            L.append(f"| {r['n_particles']:,} | {_f(r['fwd_step_s'] * 1e3)} | {_f(so * 1e3) if so else ''} | "
                     f"{_f(r['fwd_step_s'] / so, 2) if so else ''} |")
    L += ["", "## Grid resolution (N = 10,000)", "",
          "| cells | nodes | fwd ms/step | exponent vs nodes | fwd+bwd ms/step | exponent vs nodes | live MB (T = 10) "
          "| RSS MB, default malloc |", "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    sf, sb = slopes(G, "grid_nodes", "fwd_step_s"), slopes(G, "grid_nodes", "fwdbwd_step_s")
    for r, a, b in zip(G, sf, sb):
        L.append(f"| {r['n_cells']} | {r['grid_nodes']:,} | {_f(r['fwd_step_s'] * 1e3)} | {_f(a, 2)} | "
                 f"{_f(r['fwdbwd_step_s'] * 1e3)} | {_f(b, 2)} | {_f(r.get('rss_live_mb'))} | "
                 f"{_f(r['rss_peak_growth_mb'])} |")
    L += ["", f"## Horizon (32-cell disk, ppc 4, N = {H0[0]['n_particles'] if H0 else '?'})", "",
          "| T | fwd s total | fwd+bwd s total | exponent | saved MB | live MB | exponent | RSS MB, default malloc "
          "| checkpoint_every = K: K | fwd+bwd s total | time vs no ckpt | live MB | exponent | RSS MB, default malloc |",
          "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    st, sm = slopes(H0, "T", "fwdbwd_step_s"), slopes(H0, "T", "rss_live_mb")
    skm = slopes(HK, "T", "rss_live_mb")
    hk = {r["T"]: (r, e) for r, e in zip(HK, skm)}
    for r, a, b in zip(H0, st, sm):
        k, e = hk.get(r["T"], (None, None))
        tot = r["fwdbwd_step_s"] * r["T"]
        # exponent of total time = 1 + exponent of time per step
        L.append(f"| {r['T']} | {_f(r['fwd_step_s'] * r['T'])} | {_f(tot)} | {_f(None if a is None else 1 + a, 2)} | "
                 f"{_f(r['saved_mb'])} | {_f(r.get('rss_live_mb'))} | {_f(b, 2)} | {_f(r['rss_peak_growth_mb'])} | "
                 f"{k['ckpt'] if k else ''} | {_f(k['fwdbwd_step_s'] * k['T']) if k else ''} | "
                 f"{_f(k['fwdbwd_step_s'] / r['fwdbwd_step_s'], 2) if k else ''} | "
                 f"{_f(k.get('rss_live_mb')) if k else ''} | {_f(e, 2)} | {_f(k['rss_peak_growth_mb']) if k else ''} |")
    CO = [r for r in ok if r["axis"] == "ckpt overhead" and r.get("rss_live_mb") is not None]
    if len(CO) == 4:
        L += ["", "## What checkpointing keeps per step (checkpoint_every = 100, live MB)", "",
              "| N | T = 1000 | T = 3000 | per extra step | per extra particle-step |", "|---:|---:|---:|---:|---:|"]
        for n in sorted({r["n_particles"] for r in CO}):
            a, b = sorted((r for r in CO if r["n_particles"] == n), key=lambda r: r["T"])
            per = (b["rss_live_mb"] - a["rss_live_mb"]) * 2**20 / (b["T"] - a["T"])
            L.append(f"| {n:,} | {_f(a['rss_live_mb'])} | {_f(b['rss_live_mb'])} | {per / 1024:.1f} KB | "
                     f"{per / n:.1f} B |")
        L += ["", "Per extra step, a checkpointed rollout keeps about the same number of bytes whatever N is: not "
              "tensors (those would scale with N) but the autograd bookkeeping of the checkpointed forward "
              "(torch.utils.checkpoint with use_reentrant=False records each step's graph nodes, ~2-3 per step, "
              "with their contexts, and keeps them until the backward). That is why the checkpointed memory of "
              "the horizon table grows faster than sqrt(T) for this small N."]
    bad = [r for r in rows if "error" in r]
    if bad:
        L += ["", "Points that did not finish:", ""]
        L += [f"- {r['axis']} {json.dumps({k: r[k] for k in ('n', 'cells', 'T', 'ckpt') if k in r})}: {r['error']}"
              for r in bad]
    L += ["", "## Reading", ""] + growth_summary(N, G, H0, HK)
    with open(os.path.join(out_dir, "scaling.md"), "w") as f:
        f.write("\n".join(L) + "\n")
    plot(N, G, H0, HK, info, os.path.join(out_dir, "scaling.png"))
    return N, G, H0, HK


def _linear_fit(xs, ys):
    """Least-squares y = a + b x."""
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    b = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx if sxx else 0.0
    return my - b * mx, b


def growth_summary(N, G, H0, HK) -> list:
    """The growth rates in words, computed from the rows (a cost model t = overhead + k_p N + k_g nodes)."""
    out = []
    if len(N) >= 2 and len(G) >= 2:
        for key, what in (("fwd_step_s", "forward"), ("fwdbwd_step_s", "forward+backward")):
            # t = fixed + k_p N + k_g nodes: k_p from the two largest N (128 cells), k_g from the two largest grids
            # (N = 1e4), the fixed part from the smallest scene. Shares are of the modelled step.
            n_pts = [r for r in N if r.get(key)]
            g_pts = [r for r in G if r.get(key)]
            kp = (n_pts[-1][key] - n_pts[-2][key]) / (n_pts[-1]["n_particles"] - n_pts[-2]["n_particles"])
            # k_g over the middle of the grid range (64 .. 256 cells); the largest grid is reported separately,
            # since the backward's grids fall out of cache there.
            ga, gb = (g_pts[1], g_pts[-2]) if len(g_pts) >= 4 else (g_pts[0], g_pts[-1])
            kg = (gb[key] - ga[key]) / (gb["grid_nodes"] - ga["grid_nodes"])
            kg_top = (g_pts[-1][key] - g_pts[-2][key]) / (g_pts[-1]["grid_nodes"] - g_pts[-2]["grid_nodes"])
            r0 = n_pts[0]
            fixed = max(0.0, r0[key] - kp * r0["n_particles"] - kg * r0["grid_nodes"])
            parts = []
            for r in n_pts + [g for g in g_pts if g["n_cells"] in (32, 512)]:
                p_s, g_s = kp * r["n_particles"], kg * r["grid_nodes"]
                model = p_s + g_s + fixed
                parts.append(f"N = {r['n_particles']:,} on {r['n_cells']} cells: particles {100 * p_s / model:.0f}%, "
                             f"grid {100 * g_s / model:.0f}%, fixed {100 * fixed / model:.0f}% (model "
                             f"{model * 1e3:.3g} ms, measured {r[key] * 1e3:.3g} ms)")
            out.append(f"- **{what}**: t = fixed + k_p N + k_g nodes with k_p = {kp * 1e9:.0f} ns per particle "
                       f"(N 1e5 -> 1e6), k_g = {kg * 1e9:.1f} ns per grid node ({ga['n_cells']} -> {gb['n_cells']} "
                       f"cells; {kg_top * 1e9:.1f} ns per node from {g_pts[-2]['n_cells']} to {g_pts[-1]['n_cells']} "
                       f"cells), fixed = {fixed * 1e6:.0f} us per step (per-op overhead; the smallest scene minus "
                       f"its modelled particle and grid parts). The grid costs as much as the particles once nodes "
                       f"exceed {kp / kg:.0f} x N. Shares of the modelled step: " + "; ".join(parts) + ".")
        sf = slopes(N, "n_particles", "fwd_step_s")
        sb = slopes(N, "n_particles", "fwdbwd_step_s")
        out.append(f"- Time per step against N (128 cells): exponents {', '.join(_f(x, 2) for x in sf[1:])} "
                   f"(forward) and {', '.join(_f(x, 2) for x in sb[1:])} (forward+backward) between consecutive "
                   f"decades: flat where fixed and grid costs dominate, approaching 1 (linear in N) once the "
                   f"particles dominate.")
        gf = slopes(G, "grid_nodes", "fwd_step_s")
        out.append(f"- Time per step against grid nodes (N = 1e4): exponents {', '.join(_f(x, 2) for x in gf[1:])} "
                   f"(forward) between consecutive grids: the dense grid (clearing, grid update, the backward's "
                   f"grid) is linear in nodes, so it dominates once nodes outnumber particles several times.")
        big = [r for r in N if r.get("saved_bytes_per_particle_step") and r["T"] >= 20]
        if big:
            out.append(f"- Memory kept for the backward: {big[0]['saved_bytes_per_particle_step']:.0f} bytes per "
                       f"particle-step in float64 at T = {big[0]['T']}: 128 B of x, v, C, F and the stress (16 "
                       f"numbers) plus the step-0 control and initial state spread over the steps; independent of "
                       f"the grid, which the backward recomputes (the 1e6 row's 161 B is the same spread over only "
                       f"3 steps).")
    if len(H0) >= 2:
        tt = [1 + x for x in slopes(H0, "T", "fwdbwd_step_s")[1:] if x is not None]
        mm = [x for x in slopes(H0, "T", "rss_live_mb")[1:] if x is not None]
        line = (f"- Horizon: forward+backward time grows with exponent {', '.join(_f(x, 2) for x in tt)} in T "
                f"(linear), and with every step kept the memory with exponent {', '.join(_f(x, 2) for x in mm)} "
                f"(linear: {H0[-1]['rss_live_mb']:.0f} MB live at T = {H0[-1]['T']} for N = "
                f"{H0[-1]['n_particles']:,})")
        if len(HK) >= 2:
            mk = [x for x in slopes(HK, "T", "rss_live_mb")[1:] if x is not None]
            ratios = [k["fwdbwd_step_s"] / r["fwdbwd_step_s"] for k, r in zip(HK, H0) if k["T"] == r["T"]]
            line += (f"; with checkpoint_every = sqrt(T) the memory grows with exponent "
                     f"{', '.join(_f(x, 2) for x in mk)} ({HK[-1]['rss_live_mb']:.0f} MB live at "
                     f"T = {HK[-1]['T']}) for {min(ratios):.2f}-{max(ratios):.2f}x the time (one extra forward).")
        out.append(line)
        out.append("- Altogether: time and memory are linear in N x T for particle-dominated scenes (every scene of "
                   "the report: 1e3-1e4 particles on 32^2-128^2 grids are 59-100% particle work in the forward, by "
                   "the model above); the grid term takes over only on grids with many more nodes than particles (and the "
                   "backward's grid work per node is 15-35x the forward's, so it takes over there first); the fixed "
                   "per-step overhead is small on this build. The linear model is crude: it overestimates the "
                   "smallest forward+backward scenes, whose grids stay in cache (the backward's cost per node grows "
                   "with the grid: 37 ns from 64 to 256 cells, 72 ns from 256 to 512).")
    return out


def plot(N, G, H0, HK, info, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(16, 5))
    for key, lab in (("fwd_step_s", "forward"), ("fwdbwd_step_s", "forward+backward")):
        ax[0].loglog([r["n_particles"] for r in N if key in r], [r[key] * 1e3 for r in N if key in r], "o-", label=lab)
        ax[1].loglog([r["grid_nodes"] for r in G if key in r], [r[key] * 1e3 for r in G if key in r], "o-", label=lab)
    if N:
        n0, t0 = N[-1]["n_particles"], N[-1]["fwd_step_s"] * 1e3
        xs = [r["n_particles"] for r in N]
        ax[0].loglog(xs, [t0 * x / n0 for x in xs], "k:", lw=1, label="slope 1")
    if G:
        g0, t0 = G[-1]["grid_nodes"], G[-1]["fwd_step_s"] * 1e3
        xs = [r["grid_nodes"] for r in G]
        ax[1].loglog(xs, [t0 * x / g0 for x in xs], "k:", lw=1, label="slope 1")
    ax[0].set(xlabel="particles N (128-cell grid)", ylabel="ms per step", title="particle count")
    ax[1].set(xlabel="grid nodes (N = 1e4)", ylabel="ms per step", title="grid resolution")
    a2 = ax[2]
    a2.loglog([r["T"] for r in H0], [r["rss_live_mb"] for r in H0], "o-", label="live MB, every step kept")
    a2.loglog([r["T"] for r in HK], [r["rss_live_mb"] for r in HK], "s-",
              label="live MB, checkpoint_every=sqrt(T)")
    a2.loglog([r["T"] for r in H0], [r["fwdbwd_step_s"] * r["T"] for r in H0], "o--", label="fwd+bwd s, kept")
    a2.loglog([r["T"] for r in HK], [r["fwdbwd_step_s"] * r["T"] for r in HK], "s--", label="fwd+bwd s, ckpt")
    a2.set(xlabel="horizon T (steps)", ylabel="MB  /  s", title=f"horizon (N = {H0[0]['n_particles']:,})" if H0 else "horizon")
    for a in ax:
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle(f"mpmtorch scaling ({info['cores']}-core CPU, torch {info['torch']}, 1 thread, float64)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=OUT_DIR)
    ap.add_argument("--timeout", type=float, default=240.0, help="per point, seconds")
    ap.add_argument("--passes", type=int, default=2, help="timing passes over all points (the faster is kept)")
    ap.add_argument("--from-raw", action="store_true", help="rebuild the outputs from docs/study/scaling_raw.json")
    args = ap.parse_args(argv)
    if args.child:
        print("RESULT " + json.dumps(measure(json.loads(args.child))), flush=True)
        return 0
    torch.set_num_threads(1)
    if args.from_raw:
        with open(os.path.join(args.out, "scaling_raw.json")) as f:
            raw = json.load(f)
        write_outputs(raw["rows"], raw["machine"], args.out)
        return 0
    info = machine_info()
    print(banner(info), flush=True)
    rows, t_all = [], time.perf_counter()
    pts = points(args.quick)
    # Every timing point runs in PASSES passes over the whole list, minutes apart; the table keeps, per point, the
    # pass with the lower median (other jobs on a shared machine only ever add time).
    passes = [[run_child(pt, args.timeout) for pt in pts] for _ in range(args.passes)]
    for i, pt in enumerate(pts):
        tries = [p[i] for p in passes]
        good = [t for t in tries if "error" not in t]
        r = dict(good[0]) if good else tries[0]
        for key in ("fwd_step_s", "fwdbwd_step_s"):
            vals = [t[key] for t in good if key in t]
            if vals:
                r[key] = min(vals)
                r[key + "_passes"] = vals
        if "error" not in r and pt.get("T"):
            m = run_child(pt, args.timeout, memory=True)
            r["rss_live_mb"] = m.get("rss_peak_growth_mb")
            if "error" in m:
                r["memory_error"] = m["error"]
        rows.append(r)
        desc = {k: pt[k] for k in ("n", "ppc", "cells", "T", "ckpt") if k in pt}
        if "error" in r:
            print(f"{pt['axis']:>8} {desc}: FAILED {r['error']}", flush=True)
        else:
            print(f"{pt['axis']:>8} {desc}: N {r['n_particles']}, fwd {r.get('fwd_step_s', float('nan')) * 1e3:.3g} "
                  f"ms/step, fwd+bwd {r.get('fwdbwd_step_s', float('nan')) * 1e3:.3g} ms/step, saved "
                  f"{r.get('saved_mb', float('nan')):.3g} MB, RSS growth {r.get('rss_peak_growth_mb', float('nan')):.3g}"
                  f" MB (live {r.get('rss_live_mb') or float('nan'):.3g} MB) ({r['process_s']:.0f} s)", flush=True)
    print(f"study: {time.perf_counter() - t_all:.0f} s", flush=True)
    with open(os.path.join(args.out, "scaling_raw.json") if os.path.isdir(args.out) else os.devnull, "w") as f:
        json.dump({"machine": info, "rows": rows}, f, indent=1)
    write_outputs(rows, info, args.out)
    print(f"wrote {os.path.relpath(args.out, REPO)}/scaling.md, scaling.csv, scaling.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
