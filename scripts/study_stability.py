"""Stability at the extremes (issue 7): which scenes run, which our guards stop with a clear message, which fail.

    python3 scripts/study_stability.py            # regenerates docs/study/stability.md (~2 min on 2 shared cores)

Scene: the morph app's default body, a disk of diameter 0.4 at the centre of a 32-cell unit square, ppc 4
(N = 524), density 1, slip walls 3 nodes thick, quadratic B-splines, no gravity, released from a stretch
F0 = diag(1.1, 1/1.1) with a rigid rotation of 0.5 rad/s, 300 steps. Unless a row says otherwise: fixed-corotated,
E = 100, nu = 0.3, dt = stable_dt(cfl=0.5) = 0.5 dx / c (c the dilatational wave speed), out_of_domain='clamp'.

Each cell is one rollout, classified as
  stable   it finished, every value finite, total energy (kinetic + elastic) at most 1.5x its start (no external
           work is done, so MLS-MPM may only lose energy), no particle held at the clamp, at most 1% of the
           particles crushed (abs(J) < 1e-3) at the end. Inverted particles (J <= 0) are counted in the note.
  guarded  one of our guards stopped it (or, for dt, warned) with a message naming the problem: NonFiniteError /
           OutOfDomainError (naming step and quantity), the neo-Hookean J <= 0 error, the dt ValueError
           (dt_policy='error') or StabilityWarning (dt_policy='warn').
  failed   it finished without any message but the result is garbage (energy grew past 1.5x, particles pinned at
           the clamp, the body crushed), or it raised something other than our errors.
dt_policy='ignore' rows show what the solver itself does past the CFL limit; 'warn' (the default) rows what a user
sees. Gradient rows: |dL/dU_0| of the app's grid-mass loss (disk -> ring) w.r.t. an add-mode control at step 0,
float32 compared with float64 by cosine.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings

import torch

from mpmtorch.bench.machine import banner as machine_banner, machine_info

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT_DIR = os.path.join(REPO, "docs", "study")
STEPS = 300
ENERGY_GROWTH_LIMIT = 1.5
# A particle with abs(J) below this is crushed (F ~ 0: no Kirchhoff stress left); more than this fraction of the body
# crushed at the end is a wrong result, not a deformation.
COLLAPSED_J = 1e-3
COLLAPSED_FRACTION = 0.01
STRETCH = 1.1
OMEGA = 0.5


def banner(info: dict) -> str:
    return machine_banner(info, f"{info['threads']} thread", load=False)


def make_body(dtype, E=100.0, nu=0.3, n_cells=32, ppc=4.0):
    import mpmtorch
    from mpmtorch import shapes

    grid = mpmtorch.Grid.square(n_cells)
    p = shapes.sample_particles(shapes.disk((0.5, 0.5), (0.4, 0.4)), grid.dx, ppc=ppc, E=E, nu=nu, dtype=dtype)
    p.F = torch.diag(torch.tensor([STRETCH, 1.0 / STRETCH], dtype=dtype)).expand(p.n, 2, 2).clone()
    p.v = torch.stack([-(p.x[:, 1] - 0.5), p.x[:, 0] - 0.5], 1) * OMEGA
    return grid, p


def energy(x_v_F, mass, vol, mu, lam, material: str) -> float:
    """Kinetic + elastic energy, float64."""
    _, v, F = (t.detach().to(torch.float64) for t in x_v_F)
    mass, vol, mu, lam = (t.detach().to(torch.float64) for t in (mass, vol, mu, lam))
    kin = 0.5 * (mass * (v * v).sum(-1)).sum()
    J = F[:, 0, 0] * F[:, 1, 1] - F[:, 0, 1] * F[:, 1, 0]
    if material == "neo_hookean":
        logJ = torch.log(J.clamp_min(1e-300))
        psi = 0.5 * mu * ((F * F).sum((1, 2)) - 2) - mu * logJ + 0.5 * lam * logJ**2
    else:
        th = torch.atan2(F[:, 1, 0] - F[:, 0, 1], F[:, 0, 0] + F[:, 1, 1])
        c, s = torch.cos(th), torch.sin(th)
        R = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)
        psi = mu * ((F - R) ** 2).sum((1, 2)) + 0.5 * lam * (J - 1) ** 2
    return float(kin + (vol * psi).sum())


def rollout_case(dtype=torch.float64, E=100.0, nu=0.3, cfl=0.5, dt=None, dt_policy="ignore", material="fixed_corotated",
                 control=None, steps=STEPS, out_of_domain="clamp", walls="slip", push=0.0) -> dict:
    """One rollout; returns {'status', 'note', ...}."""
    import mpmtorch
    from mpmtorch.physics.stability import NonFiniteError, OutOfDomainError, SimulationError, StabilityWarning
    from mpmtorch.ops.stencil import margins

    grid, p = make_body(dtype, E, nu)
    if push:
        p.v = p.v + torch.tensor([push, 0.0], dtype=dtype)
    wall_obj = mpmtorch.Walls.none() if walls == "none" else mpmtorch.Walls.all(walls, 3)
    mat = mpmtorch.NeoHookean() if material == "neo_hookean" else mpmtorch.FixedCorotated()
    probe = mpmtorch.Simulator(grid, [mat], dt=1.0, dt_policy="ignore")
    # dx / (c + |v|max) with the initial velocities: the limit the rollout's dt guard uses.
    limit = probe.stable_dt(p, probe.initial_state(p), cfl=1.0)
    if dt is None:
        dt = cfl * limit
    info = {"dt": dt, "cfl_number": dt / limit}
    controls = None
    if control is not None:
        controls = mpmtorch.ControlSchedule({0: control.to(dtype)}, "add")
    mu, lam = mpmtorch.lame_parameters(p.E, p.nu)
    F_start = p.F if control is None else p.F + control.to(dtype)
    e0 = energy((p.x, p.v, F_start), p.mass, p.vol, mu, lam, material)
    caught = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            sim = mpmtorch.Simulator(grid, [mat], dt=dt, dt_policy=dt_policy, out_of_domain=out_of_domain,
                                     walls=wall_obj)
            with torch.no_grad():
                r = sim.rollout(p, steps, controls)
            err = None
        except NonFiniteError as e:
            err = ("guarded", f"NonFiniteError at step {e.step} ({e.quantity})")
        except OutOfDomainError as e:
            err = ("guarded", f"OutOfDomainError at step {e.step}")
        except SimulationError as e:
            err = ("guarded", f"{'neo-Hookean J <= 0' if 'neo-Hookean' in str(e) else type(e).__name__} at step "
                              f"{e.step}")
        except ValueError as e:
            err = ("guarded", "ValueError: dt exceeds the CFL limit") if "CFL" in str(e) else \
                ("failed", f"ValueError: {str(e)[:80]}")
        except Exception as e:  # noqa: BLE001  (the study must record crashes, not stop at them)
            err = ("failed", f"crash {type(e).__name__}: {str(e)[:80]}")
    warned = any(issubclass(w.category, StabilityWarning) for w in caught)
    if err is not None:
        return {**info, "status": err[0], "note": err[1] + ("; StabilityWarning issued first" if warned else ""),
                "warned": warned}
    f = r.final
    finite = all(bool(torch.isfinite(t).all()) for t in (f.x, f.v, f.C, f.F))
    if not finite:
        return {**info, "status": "failed", "note": "non-finite values, no error raised", "warned": warned}
    e1 = energy((f.x, f.v, f.F), p.mass, p.vol, mu, lam, material)
    lo_m, hi_m = margins(sim.order)
    lo, hi = lo_m * grid.dx, (grid.res[0] - hi_m) * grid.dx
    x = f.x.detach().to(torch.float64)
    eps = 2e-3 * grid.dx  # the clamp holds a particle 1e-3 dx inside the last position its stencil fits
    pinned = int(((x <= lo + eps) | (x >= hi - eps)).any(1).sum())
    ratio = e1 / e0 if e0 > 0 else float("inf")
    J = (f.F[:, 0, 0] * f.F[:, 1, 1] - f.F[:, 0, 1] * f.F[:, 1, 0]).to(torch.float64)
    collapsed = int((J.abs() < COLLAPSED_J).sum())
    inverted = int((J <= 0).sum())
    extent = float((x.max(0).values - x.min(0).values).max())
    out = {**info, "energy_ratio": ratio, "pinned": pinned, "J_min": float(J.min()), "J_max": float(J.max()),
           "collapsed": collapsed, "inverted": inverted, "extent": extent, "warned": warned}
    note = f"energy x{ratio:.3g}, J in [{float(J.min()):.2g}, {float(J.max()):.2g}]"
    if inverted:
        note += f", {inverted}/{p.n} inverted (J <= 0)"
    if collapsed:
        note += f", {collapsed}/{p.n} collapsed (abs(J) < {COLLAPSED_J:g}), body extent {extent:.2g}"
    # Without walls, out_of_domain='clamp' holding particles at the grid's edge is the documented behaviour.
    clamp_expected = walls == "none" and out_of_domain == "clamp"
    if pinned:
        note += f", {pinned} particles pinned at the clamp" + (" (documented for out_of_domain='clamp')"
                                                               if clamp_expected else "")
    if (ratio <= ENERGY_GROWTH_LIMIT or clamp_expected) and (not pinned or clamp_expected) \
            and collapsed <= COLLAPSED_FRACTION * p.n:
        status = "stable"
    else:
        status = "failed"
    if warned:
        note += "; StabilityWarning issued"
        if status == "failed":
            status = "guarded"
    return {**out, "status": status, "note": note}


def morph_config(overrides=()):
    """The morph app's composed default config (disk -> ring)."""
    from hydra import compose, initialize_config_dir

    from mpmtorch.app.config import register_configs

    register_configs()
    with initialize_config_dir(config_dir=os.path.join(REPO, "mpmtorch", "configs"), version_base="1.3"):
        return compose(config_name="morph", overrides=list(overrides))


def gradient_case(T: int, dtype) -> dict:
    """|dL/dU_0| of the app's disk -> ring grid-mass loss after T steps (the morph app's own objects)."""
    import mpmtorch
    from mpmtorch.app import build

    cfg = morph_config()
    grid = build.make_grid(cfg.sim)
    p = build.make_particles(cfg.scene, cfg.material, grid, dtype, 0)
    sim = build.make_simulator(cfg.sim, cfg.material, grid, p)
    tx, tm, _ = build.make_target_points(cfg.target, grid, dtype, 0)
    loss = build.make_loss(cfg.loss, grid, p, tx, tm, 2, "compiled")
    U = torch.zeros(p.n, 2, 2, dtype=dtype, requires_grad=True)
    t0 = time.perf_counter()
    try:
        r = sim.rollout(p, T, mpmtorch.ControlSchedule({0: U}, "add"))
        total, _ = loss(r.final)
        (g,) = torch.autograd.grad(total, [U])
    except Exception as e:  # noqa: BLE001
        return {"status": "failed", "note": f"{type(e).__name__}: {str(e)[:80]}", "grad": None}
    finite = bool(torch.isfinite(g).all())
    return {"status": "stable" if finite else "failed", "grad": g.detach().to(torch.float64),
            "norm": float(g.norm()), "loss": float(total.detach()), "seconds": time.perf_counter() - t0,
            "note": f"norm g = {float(g.norm()):.3g}" if finite else "non-finite gradient, no error raised"}


EXPLANATIONS = {
    "collapse": (
        "**Why: the body is crushed (J -> 0), and fixed-corotated lets it stay crushed.** Its energy density at "
        "F = 0 is finite, 2 mu + lam/2 = 106 here (mu = 38.5, lam = 57.7), and its Kirchhoff stress tau = P F^T "
        "vanishes as F -> 0, so a body given more energy than that in compression passes through J = 0 and nothing "
        "pushes it back. Every value stays finite, so no guard fires. (1) An isotropic add-mode control "
        "U = s I (s = 1/sqrt(2), norm 1) takes F from the rest stretch to about diag(1.81, 1.62), J = 2.9, an "
        "elastic energy density of about 140. The body springs back and implodes; within ~10 steps all 524 "
        "particles meet at one point (body extent 0, every J = 0 after 300 steps) and stay there. "
        "It is not a time-step problem: at cfl 0.25, 0.1 and 0.05 the "
        "same control crushes the body too (|U| = 0.7 does not; |U| = 1.5 does). Neo-Hookean (energy -> infinity as "
        "J -> 0) survives the same control (the neighbouring cell), or raises its J <= 0 error. (2) A body thrown "
        "at a slip wall at v_x = 20 (kinetic energy density 1/2 rho v^2 = 200 > 106; a supersonic impact, "
        "c = 11.6) is flattened against the wall to J = 0 everywhere (extent 0.41 along the wall) and stays flat. "
        "The guard for it is opt-in, since it costs a reduction per step: Simulator(min_J=1e-3) raises a "
        "NonFiniteError naming the step and the crushed particle (tests/test_sim_extremes.py::"
        "test_min_J_guard_names_a_crushed_particle), and FixedCorotated's docstring says its energy is bounded at "
        "J = 0. The cells above run with the default min_J = 0, so they show what an unguarded run does."),
    "energy": ("**Why: energy grew without a non-finite value**, a slow instability (dt above the stable limit for "
               "the current deformation or velocity) that had not yet overflowed."),
    "pinned": ("**Why: particles reached the clamp with walls on**: the body left the band the walls should hold "
               "it in, a sign of an unstable step."),
    "gradient": ("**Why: float32 round-off** accumulates over the backward of a long horizon; the float32 gradient "
                 "is no longer the float64 one."),
    "unknown": "**Why:** not analysed; rerun the cell and inspect the state (see study_stability.rollout_case).",
}


def _failure_mode(r: dict) -> str:
    if r.get("collapsed"):
        return "collapse"
    if "float32 gradient" in r.get("note", ""):
        return "gradient"
    if r.get("pinned"):
        return "pinned"
    if r.get("energy_ratio", 0) > ENERGY_GROWTH_LIMIT:
        return "energy"
    return "unknown"


def cell(r: dict) -> str:
    return f"**{r['status']}**: {r['note']}"


def build_table(quick: bool = False):
    f64, f32 = torch.float64, torch.float32
    rows = []  # (section, label, {column: result})

    def both(label, section, **kw):
        rows.append((section, label, {"float64": rollout_case(f64, **kw), "float32": rollout_case(f32, **kw)}))

    Es = [1e1, 1e3, 1e6] if quick else [1e1, 1e2, 1e3, 1e4, 1e5, 1e6]
    _, p100 = make_body(torch.float64, 100.0, 0.3)
    import mpmtorch

    dt100 = 0.5 * mpmtorch.Simulator(mpmtorch.Grid.square(32), dt=1.0, dt_policy="ignore").stable_dt(p100, cfl=1.0)
    for E in Es:
        rows.append(("E (dt = stable_dt(cfl=0.5) of each E)", f"E = {E:g}",
                     {"float64": rollout_case(f64, E=E), "float32": rollout_case(f32, E=E)}))
    for E in Es:
        rows.append((f"E at the fixed dt = {dt100:.3g} s of E = 100 (float64)", f"E = {E:g}",
                     {"dt_policy=ignore": rollout_case(f64, E=E, dt=dt100, dt_policy="ignore"),
                      "dt_policy=warn": rollout_case(f64, E=E, dt=dt100, dt_policy="warn"),
                      "dt_policy=error": rollout_case(f64, E=E, dt=dt100, dt_policy="error")}))
    for nu in ([0.0, 0.49] if quick else [0.0, 0.3, 0.45, 0.49, 0.499]):
        rows.append(("nu (dt = stable_dt(cfl=0.5))", f"nu = {nu:g}",
                     {"fixed-corotated, float64": rollout_case(f64, nu=nu),
                      "fixed-corotated, float32": rollout_case(f32, nu=nu),
                      "neo-Hookean, float64": rollout_case(f64, nu=nu, material="neo_hookean")}))
    for cfl in ([0.5, 1.0, 2.0] if quick else [0.1, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 3.0]):
        rows.append(("CFL number (dt = cfl dx / (c + |v|max))", f"cfl = {cfl:g}",
                     {"float64, ignore": rollout_case(f64, cfl=cfl),
                      "float32, ignore": rollout_case(f32, cfl=cfl),
                      "float64, warn": rollout_case(f64, cfl=cfl, dt_policy="warn")}))
    for push in ([20.0] if quick else [5.0, 20.0]):
        rows.append(("a body thrown at the right wall, initial velocity +v_x added (float64, cfl 0.5 of c + max speed)",
                     f"v_x = {push:g}",
                     {"slip walls, clamp": rollout_case(f64, push=push),
                      "no walls, clamp": rollout_case(f64, push=push, walls="none"),
                      "no walls, error": rollout_case(f64, push=push, walls="none", out_of_domain="error")}))
    gen = torch.Generator().manual_seed(0)
    _, pn = make_body(torch.float64)
    direction = torch.randn(pn.n, 2, 2, generator=gen, dtype=torch.float64)
    direction = direction / direction.norm(dim=(1, 2), keepdim=True)
    eye = torch.eye(2, dtype=torch.float64) / math.sqrt(2.0)
    for norm in ([0.1, 2.0] if quick else [0.1, 0.3, 0.5, 1.0, 2.0]):
        U_rand = direction * norm
        U_exp = eye.expand(pn.n, 2, 2) * norm  # isotropic expansion: J = (1.1 s)(s / 1.1), s = 1 + norm / sqrt(2)
        rows.append(("add-mode control at step 0, per-particle norm (float64, cfl 0.5)", f"norm U = {norm:g}",
                     {"random U, corotated": rollout_case(f64, control=U_rand),
                      "random U, neo-Hookean": rollout_case(f64, control=U_rand, material="neo_hookean"),
                      "expansion U, corotated": rollout_case(f64, control=U_exp),
                      "expansion U, neo-Hookean": rollout_case(f64, control=U_exp, material="neo_hookean"),
                      "compression -U, corotated": rollout_case(f64, control=-U_exp)}))
    grads = []
    for T in ([100, 1000] if quick else [100, 1000, 3000]):
        g64, g32 = gradient_case(T, f64), gradient_case(T, f32)
        if g64["grad"] is not None and g32["grad"] is not None:
            cos = float(torch.nn.functional.cosine_similarity(g64["grad"].flatten(), g32["grad"].flatten(), dim=0))
            rel = float((g32["grad"] - g64["grad"]).norm() / g64["grad"].norm())
            g32["note"] += f", cosine to float64 {cos:.4f}, rel. diff {rel:.2g}"
            if not cos > 0.99 and g32["status"] == "stable":
                g32["status"] = "failed"
                g32["note"] += " (float32 gradient disagrees)"
        grads.append((T, g64, g32))
        rows.append(("long horizon: norm of dL/dU_0 (grid-mass loss, disk -> ring)", f"T = {T}",
                     {"float64": g64, "float32": g32}))
    return rows, dt100


def write_md(rows, info, dt100, out_dir, seconds):
    os.makedirs(out_dir, exist_ok=True)
    L = ["# Stability at the extremes (issue 7)", "",
         "Regenerate: `python3 scripts/study_stability.py` (scene and criteria in its docstring; "
         f"{seconds:.0f} s here). {banner(info)}.", "",
         "Categories: **stable** (finite, energy at most x1.5 its start, nothing pinned at the clamp), **guarded** (our "
         "guard raised or warned with a message naming the problem), **failed** (a finite but wrong result and no "
         "message, or an unexpected crash). Notes give the energy ratio end/start and the range of J = det F at the "
         "end, or the error and its step.", ""]
    counts = {}
    section = None
    for sec, label, cols in rows:
        if sec != section:
            section = sec
            names = list(cols)
            L += ["", f"## {sec}", "", "| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        L.append(f"| {label} | " + " | ".join(cell(cols[n]) for n in names) + " |")
        for r in cols.values():
            counts[r["status"]] = counts.get(r["status"], 0) + 1
    summary = ", ".join(f"{counts.get(k, 0)} {k}" for k in ("stable", "guarded", "failed"))
    L.insert(6, f"Summary: {summary} cells.")
    L += ["", "## Failed cells explained", ""]
    failed = [(sec, label, name, r) for sec, label, cols in rows for name, r in cols.items() if r["status"] == "failed"]
    if not failed:
        L.append("None.")
    seen = set()
    for sec, label, name, r in failed:
        L.append(f"- {sec}, {label}, {name}: {r['note']}.")
        mode = _failure_mode(r)
        if mode not in seen:
            seen.add(mode)
            L += ["", "  " + EXPLANATIONS.get(mode, EXPLANATIONS["unknown"]), ""]
    with open(os.path.join(out_dir, "stability.md"), "w") as f:
        f.write("\n".join(L) + "\n")
    return counts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=OUT_DIR)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    info = machine_info()
    print(banner(info), flush=True)
    t0 = time.perf_counter()
    rows, dt100 = build_table(args.quick)
    for sec, label, cols in rows:
        for name, r in cols.items():
            print(f"{sec[:40]:40} | {label:12} | {name:26} | {r['status']:8} | {r['note']}", flush=True)
    counts = write_md(rows, info, dt100, args.out, time.perf_counter() - t0)
    print(f"summary: {counts}; wrote {os.path.relpath(args.out, REPO)}/stability.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
