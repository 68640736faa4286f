"""Gradient health (issue 7): how the control gradient grows or decays with the horizon, and what the remedies do.

    python3 scripts/study_gradients.py            # ~5 min on 2 shared cores; writes docs/study/gradients.md, .png

Part 1 -- gradient vs horizon. The morph app's default scene (disk -> ring, 32 cells, ppc 4, fixed-corotated E = 100,
dt = stable_dt(cfl=0.5), grid-mass loss, all composed from mpmtorch/configs) with sim.steps = T and one add-mode
control at step 0: |dL/dU_0| for T = 25 .. 800 in float64 and float32 (cosine between the two). And from one
T = 800 rollout with controls every 25 steps: |dL/dU_k| against the distance T - k to the horizon.

Part 2 -- remedies, on a horizon 3x the default (sim.steps = 180, 6 controls every 30 steps, the same dt), each an
in-process ``run_morph`` with logging off and one thread: Adam (lr 0.05, 20 iterations) without and with
optim.clip_grad_norm; Algorithm 1 (5 iterations) with normalized = true (the default, d = g / |g|) and false
(d = g); and the shorter control horizon: the same 180 steps as chain = 3 stages of 60 steps (each stage optimized
with Algorithm 1 for 5 iterations, the report's animation extension), against one 180-step stage.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import torch

from mpmtorch.bench.machine import banner as machine_banner, machine_info

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT_DIR = os.path.join(REPO, "docs", "study")
CONFIG_DIR = os.path.join(REPO, "mpmtorch", "configs")
HORIZONS = (25, 50, 100, 200, 400, 800)
LONG_T, LONG_STRIDE = 800, 25
REMEDY_T = 180
PERTURBATION = 0.3
QUIET = ["logging=quiet", "logging.image_every=1000000", "logging.frames_every=1000000", "sim.threads=1",
         "overwrite=true"]


def banner(info: dict) -> str:
    return machine_banner(info, f"{info['threads']} thread (torch.set_num_threads(1))")


def compose(overrides):
    from hydra import compose as _compose, initialize_config_dir

    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return _compose(config_name="morph", overrides=list(overrides))


def problem(cfg, dtype):
    from mpmtorch.app import build

    grid = build.make_grid(cfg.sim)
    p = build.make_particles(cfg.scene, cfg.material, grid, dtype, 0)
    sim = build.make_simulator(cfg.sim, cfg.material, grid, p)
    tx, tm, _ = build.make_target_points(cfg.target, grid, dtype, 0)
    loss = build.make_loss(cfg.loss, grid, p, tx, tm, int(cfg.sim.order), cfg.sim.backend, float(cfg.scene.density))
    return sim, p, loss


def grad_vs_horizon():
    import mpmtorch

    rows = []
    for T in HORIZONS:
        row = {"T": T}
        grads = {}
        for name, dtype, start in (("float64", torch.float64, "zero"), ("float32", torch.float32, "zero"),
                                   ("moving_float64", torch.float64, "random"),
                                   ("moving_float32", torch.float32, "random")):
            cfg = compose([f"sim.steps={T}"])
            sim, p, loss = problem(cfg, dtype)
            U = torch.zeros(p.n, 2, 2, dtype=dtype)
            if start == "random":
                # A body in motion: a seeded random add-mode control of norm PERTURBATION per particle.
                d = torch.randn(p.n, 2, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
                U = (PERTURBATION * d / d.norm(dim=(1, 2), keepdim=True)).to(dtype)
            U.requires_grad_(True)
            t0 = time.perf_counter()
            r = sim.rollout(p, T, mpmtorch.ControlSchedule({0: U}, "add"))
            total, _ = loss(r.final)
            (g,) = torch.autograd.grad(total, [U])
            grads[name] = g.detach().to(torch.float64)
            row[f"norm_{name}"] = float(g.norm())
            row[f"max_{name}"] = float(g.norm(dim=(1, 2)).max())
            row[f"loss_{name}"] = float(total.detach())
            row[f"seconds_{name}"] = time.perf_counter() - t0
        cos = torch.nn.functional.cosine_similarity
        row["cosine_f32_f64"] = float(cos(grads["float64"].flatten(), grads["float32"].flatten(), dim=0))
        row["cosine_moving_f32_f64"] = float(cos(grads["moving_float64"].flatten(),
                                                 grads["moving_float32"].flatten(), dim=0))
        row["dt"] = sim.dt
        rows.append(row)
        print(f"T = {T:4d}: |dL/dU0| float64 {row['norm_float64']:.4g}, float32 {row['norm_float32']:.4g}, "
              f"cosine {row['cosine_f32_f64']:.6f}; moving body: |dL/dU0| {row['norm_moving_float64']:.4g}, "
              f"cosine {row['cosine_moving_f32_f64']:.6f}, loss {row['loss_moving_float64']:.4f} "
              f"({row['seconds_float64']:.1f} s)", flush=True)
    # One long rollout with controls every LONG_STRIDE steps: gradient against distance to the horizon.
    cfg = compose([f"sim.steps={LONG_T}"])
    sim, p, loss = problem(cfg, torch.float64)
    sched = mpmtorch.ControlSchedule.every(LONG_STRIDE, LONG_T, p.n, "add", torch.float64)
    r = sim.rollout(p, LONG_T, sched)
    total, _ = loss(r.final)
    gs = torch.autograd.grad(total, sched.parameters())
    per_k = [{"k": k, "distance": LONG_T - k, "norm": float(g.norm())} for k, g in zip(sched.steps, gs)]
    return rows, per_k


def run_remedy(name, overrides, out_root):
    from mpmtorch.app.morph import run_morph

    cfg = compose(QUIET + list(overrides))
    out = os.path.join(out_root, name)
    c0, t0 = time.process_time(), time.perf_counter()
    m = run_morph(cfg, out)
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    hist = [h for s in m["stages"] for h in s["history"]]
    grad_norms = []
    for s in range(1, int(cfg.chain) + 1):
        ck = os.path.join(out, f"checkpoint_stage{s}.pt")
        if os.path.exists(ck):
            data = torch.load(ck, weights_only=False)
            grad_norms += [h["grad_norm"] for h in data["solver"]["history"]]
    row = {"name": name, "overrides": " ".join(overrides), "iterations": m["iterations"], "loss": m["loss"],
           "initial_loss": m["initial_loss"], "iou": m.get("iou"), "ejected": m.get("ejected_mass_fraction"),
           "cpu_s": cpu, "wall_s": wall, "history": hist, "grad_norms": grad_norms,
           "rejected": sum(s.get("rejected_nonfinite", 0) for s in m["stages"])}
    print(f"{name:>28}: loss {m['initial_loss']:.4f} -> {m['loss']:.4f}, IoU {m.get('iou', float('nan')):.3f}, "
          f"{m['iterations']} it, cpu {cpu:.1f} s, wall {wall:.1f} s, |g| first {grad_norms[:1]}", flush=True)
    return row


def remedies(out_root, quick=False):
    T, stride = REMEDY_T, REMEDY_T // 6
    long = [f"sim.steps={T}", f"control.stride={stride}"]
    adam = long + ["optim=adam", "optim.max_iterations=" + ("5" if quick else "20"), "optim.tol=0"]
    alg = long + ["optim=algorithm1", "optim.max_iterations=" + ("2" if quick else "5"), "optim.tol=0"]
    runs = [("adam, no clip", adam), ("adam, clip 0.1", adam + ["optim.clip_grad_norm=0.1"]),
            ("adam, clip 0.01", adam + ["optim.clip_grad_norm=0.01"]),
            ("algorithm1, normalized", alg), ("algorithm1, unnormalized", alg + ["optim.normalized=false"]),
            ("algorithm1, unnormalized, step 50", alg + ["optim.normalized=false", "optim.step_size=50"]),
            ("algorithm1, chain 3 x 60 steps", ["sim.steps=60", "control.stride=10", "chain=3", "optim=algorithm1",
                                                "optim.max_iterations=" + ("2" if quick else "5"), "optim.tol=0"])]
    # Warm-up: the first run_morph of a process pays one-off costs (lazy imports, first op calls).
    run_remedy("warm-up", ["sim.steps=10", "control.stride=10", "optim.max_iterations=1"], out_root)
    return [run_remedy(n, o, out_root) for n, o in runs]


def _f(v, d=3):
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.{d}g}"
    return str(v)


def write_outputs(rows, per_k, rem, info, out_dir, seconds):
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "gradients.json"), "w") as f:
        json.dump({"machine": info, "horizon": rows, "per_control": per_k, "remedies": rem}, f, indent=1)
    # Growth per step, fitted on log |g| between consecutive horizons.
    rates = [None] + [math.log(b["norm_float64"] / a["norm_float64"]) / (b["T"] - a["T"]) for a, b in zip(rows, rows[1:])]
    L = ["# Gradient health (issue 7)", "",
         f"Regenerate: `python3 scripts/study_gradients.py` (scene and runs in its docstring; {seconds:.0f} s here). "
         f"{banner(info)}. Raw numbers: `gradients.json`; plot: `gradients.png`.", "",
         f"## |dL/dU_0| against the horizon (default disk -> ring scene, dt = {rows[0]['dt']:.4g} s)", "",
         f"At rest: U_0 = 0 (the optimizers' starting point; the disk stays put, so the loss is the same at every T). "
         f"Moving: U_0 a seeded random control of norm {PERTURBATION} per particle (the body rings and deforms).", "",
         "| T | at rest: abs(dL/dU_0) | log-growth per step | max per particle | float32 | cosine f32 vs f64 "
         "| moving: loss at T | abs(dL/dU_0) | float32 | cosine f32 vs f64 |",
         "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r, g in zip(rows, rates):
        L.append(f"| {r['T']} | {_f(r['norm_float64'], 4)} | {_f(g, 3)} | "
                 f"{_f(r['max_float64'])} | {_f(r['norm_float32'], 4)} | {r['cosine_f32_f64']:.6f} | "
                 f"{_f(r['loss_moving_float64'], 4)} | {_f(r['norm_moving_float64'], 4)} | "
                 f"{_f(r['norm_moving_float32'], 4)} | {r['cosine_moving_f32_f64']:.6f} |")
    L += ["", f"## |dL/dU_k| against the distance to the horizon (one T = {LONG_T} rollout, controls every "
          f"{LONG_STRIDE} steps)", "", "| T - k | " + " | ".join(str(r["distance"]) for r in per_k[::4]) + " |",
          "|---|" + "---:|" * len(per_k[::4]), "| norm | " + " | ".join(_f(r["norm"]) for r in per_k[::4]) + " |"]
    L += ["", f"## Remedies on a {REMEDY_T}-step horizon (3x the default; 6 controls)", "",
          "First abs(g): the gradient norm the solver recorded in its first iteration (Adam records it after "
          "clipping; Algorithm 1 the root-sum-square over the control steps).", "",
          "| run | overrides | iterations | first abs(g) | loss start -> end | IoU | ejected | CPU s | wall s | rejected |",
          "|---|---|---:|---:|---|---:|---:|---:|---:|---:|"]
    for r in rem:
        g0 = r["grad_norms"][0] if r["grad_norms"] else None
        L.append(f"| {r['name']} | `{r['overrides']}` | {r['iterations']} | {_f(g0)} | "
                 f"{_f(r['initial_loss'], 4)} -> {_f(r['loss'], 4)} | {_f(r['iou'])} | {_f(r['ejected'])} | "
                 f"{_f(r['cpu_s'])} | {_f(r['wall_s'])} | {r['rejected']} |")
    L += ["", "## Reading", ""] + reading(rows, per_k, rem)
    with open(os.path.join(out_dir, "gradients.md"), "w") as f:
        f.write("\n".join(L) + "\n")
    plot(rows, per_k, rem, info, os.path.join(out_dir, "gradients.png"))


def reading(rows, per_k, rem) -> list:
    """The findings in words, from the numbers above."""
    out = []
    n0 = [r["norm_float64"] for r in rows]
    n1 = [r["norm_moving_float64"] for r in rows]
    cos = min(min(r["cosine_f32_f64"], r["cosine_moving_f32_f64"]) for r in rows)
    rates = [math.log(b["norm_float64"] / a["norm_float64"]) / (b["T"] - a["T"]) for a, b in zip(rows, rows[1:])]
    out.append(f"- **No explosion, no vanishing up to T = {rows[-1]['T']}.** abs(dL/dU_0) stays within "
               f"{min(n0):.3g}-{max(n0):.3g} at rest and {min(n1):.3g}-{max(n1):.3g} for the moving body, from "
               f"T = {rows[0]['T']} to {rows[-1]['T']} ({rows[-1]['T'] // rows[0]['T']}x the horizon); the fitted "
               f"log-growth per step is between {min(rates):.3g} and {max(rates):.3g}, i.e. no exponential trend: "
               f"the norm oscillates with the body's elastic vibration (the per-control norms of one rollout swing "
               f"between {min(r['norm'] for r in per_k):.3g} and {max(r['norm'] for r in per_k):.3g} with the "
               f"distance to the horizon). This elastic scene at CFL 0.5 is damped (the MLS-MPM transfer loses "
               f"energy, see stability.md), which bounds the tangent dynamics.")
    out.append(f"- **float32 gradients match float64** (1 - cosine <= {1 - cos:.1e} at every horizon and both starting "
               f"points), so float32 is safe for the gradient of this scene up to T = {rows[-1]['T']}.")
    by = {r["name"]: r for r in rem}

    def res(name):
        r = by.get(name)
        return (f"{r['loss']:.3g} (IoU {r['iou']:.3f}, {r['cpu_s']:.2g} s CPU, {r['iterations']} it"
                + (f", {r['rejected']} non-finite trials rejected" if r["rejected"] else "") + ")") if r else "?"

    out.append(f"- **Clipping (Adam)** changes little here because nothing explodes: final loss {res('adam, no clip')} "
               f"without, {res('adam, clip 0.1')} with clip 0.1, {res('adam, clip 0.01')} with 0.01. Adam's "
               f"update is nearly invariant to the gradient's scale, so clipping only evens out the scale between "
               f"iterations. In all three the loss climbs again after 6-9 iterations (the plot): lr 0.05 is too "
               f"large for this horizon, JointOptimizer stops on `patience` (before max_iterations, even with "
               f"tol = 0) and returns its best iterate; a smaller lr is the remedy there (in the speed-accuracy "
               f"sweep, lr 0.01 with 120 iterations beats Algorithm 1 on the default horizon), not clipping.")
    out.append(f"- **Normalized steps (Algorithm 1)** remove the step-size tuning: normalized {res('algorithm1, normalized')}; "
               f"unnormalized with the same step_size {res('algorithm1, unnormalized')} (its step alpha g is "
               f"{by['algorithm1, unnormalized']['grad_norms'][0]:.2g}x the length of the normalized one); unnormalized with step_size 50 "
               f"{res('algorithm1, unnormalized, step 50')}: it gets close but its first trials overshoot into "
               f"non-finite rollouts (rejected by the guard, then halved)." if "algorithm1, unnormalized" in by else "")
    out.append(f"- **A shorter control horizon** helps most: the same {REMEDY_T} steps optimized as chain = 3 stages of "
               f"60 steps reach {res('algorithm1, chain 3 x 60 steps')}, against {res('algorithm1, normalized')} for "
               f"one {REMEDY_T}-step stage. Each stage's problem is the default's, whose controls act within 60 steps "
               f"of their loss.")
    return [ln for ln in out if ln]


def plot(rows, per_k, rem, info, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, ax = plt.subplots(1, 3, figsize=(16, 5))
    ax[0].loglog([r["T"] for r in rows], [r["norm_float64"] for r in rows], "o-", label="float64")
    ax[0].loglog([r["T"] for r in rows], [r["norm_float32"] for r in rows], "x--", label="float32")
    ax[0].loglog([r["T"] for r in rows], [r["norm_moving_float64"] for r in rows], "s-", label="moving, float64")
    ax[0].loglog([r["T"] for r in rows], [r["norm_moving_float32"] for r in rows], "+--", label="moving, float32")
    ax[0].set(xlabel="horizon T (steps)", ylabel="|dL/dU_0|", title="gradient vs horizon")
    ax[0].set_xticks([r["T"] for r in rows], [str(r["T"]) for r in rows])
    ax[0].xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax[1].semilogy([r["distance"] for r in per_k], [r["norm"] for r in per_k], "o-")
    ax[1].set(xlabel="T - k (steps from control to horizon)", ylabel="|dL/dU_k|",
              title=f"one T = {LONG_T} rollout, controls every {LONG_STRIDE}")
    for r in rem:
        ax[2].semilogy(range(1, len(r["history"]) + 1), r["history"], "o-", ms=3, label=r["name"])
    ax[2].set(xlabel="iteration (chain: stages one after another)", ylabel="loss",
              title=f"remedies, {REMEDY_T}-step horizon")
    for a in ax:
        a.grid(True, which="both", alpha=0.3)
    ax[0].legend()
    ax[2].legend(fontsize=7)
    fig.suptitle(f"mpmtorch gradient health, disk -> ring ({info['cores']}-core CPU, torch {info['torch']}, 1 thread)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=OUT_DIR)
    ap.add_argument("--runs-dir", default="/tmp/mpmtorch_study/gradients")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from mpmtorch.app.config import register_configs

    register_configs()
    info = machine_info()
    print(banner(info), flush=True)
    t0 = time.perf_counter()
    rows, per_k = grad_vs_horizon()
    rem = remedies(args.runs_dir, args.quick)
    write_outputs(rows, per_k, rem, info, args.out, time.perf_counter() - t0)
    print(f"wrote {os.path.relpath(args.out, REPO)}/gradients.md, gradients.png, gradients.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
