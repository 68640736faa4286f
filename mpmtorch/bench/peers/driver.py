"""Peer benchmark: the same differentiable MLS-MPM problem in mpmtorch, NVIDIA Warp and Taichi, in one run.

    mpmtorch-bench-peers [--dim 2|3] [--grids 64 128] [--steps 200] [--threads 1|2] [--repeats 5]
                         [--peers warp taichi] [--json]
    python3 -m mpmtorch.bench.peers ...

The problem (mpmtorch.bench.peers.problem): a 2D elastic disk, 4 particles per cell (--dim 2, the default; grids 64
and 128), or a 3D elastic ball, 8 particles per cell (--dim 3; grids 32 and 48, 3,648 and 12,568 particles; 64 has
29,464), fixed-corotated E = 1e3, nu = 0.2, quadratic MLS-MPM, gravity, slip walls 3 nodes thick, dt = 1e-4,
T steps, a grid-mass loss of the final state and its gradient w.r.t. an add-mode F control at step 0. In 3D, Warp
runs warp_peer3d.py's kernels and Taichi the same D-generic kernels as in 2D, with a Newton polar decomposition for
the closest rotation (Taichi 1.7.4 cannot differentiate its 3D SVD). The 3D warm-up is long: Taichi compiles its 3D
gradient kernels for about 3 minutes per grid and scalar type on a cold offline cache, and Warp's per-step grids
take (n_cells + 1)^3 x 7 scalars x T, twice with gradients (0.66 GB in float32 at 48 cells and 100 steps).

1. Agreement, float64: on every grid, each peer's loss and dL/dU are compared with mpmtorch's (compiled backend):
   loss relative difference |L - L_mpmtorch| / |L_mpmtorch| <= LOSS_RTOL and gradient relative L2
   |g - g_mpmtorch| / |g_mpmtorch| <= GRAD_RTOL (the cosine is printed too). A peer that disagrees is reported and
   not timed.
2. Timing, float32: mpmtorch (compiled backend, torch.set_num_threads(threads)), Warp (CPU device: its CPU launches
   run on one thread whatever --threads says) and Taichi (CPU arch, cpu_max_num_threads = threads), on the same
   scene. Each implementation is built and warmed up first (one forward and one forward+backward: Warp's and
   Taichi's JIT compilation is not in the timings), then the repeats run round-robin over the implementations, so
   a change in the machine's load falls on all of them alike. forward = the T-step rollout and the loss without
   gradients (mpmtorch under torch.no_grad(), Warp without a tape, Taichi without ti.ad.Tape); forward+backward =
   the rollout and the loss recorded (autograd, wp.Tape, ti.ad.Tape) and dL/dU. Medians over the repeats, per step
   (/ T) and in total; process CPU time beside the wall time. Ratios are peer time / mpmtorch time (> 1: mpmtorch
   is faster).

Warp and Taichi are optional (``pip install 'mpmtorch[peers]'``); a peer that is not installed is reported and
left out. Nothing is imported or initialized at import time.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
from typing import Optional, Sequence

import numpy as np
import torch

from ..machine import cpu_model
from ..meters import time_ms
from .problem import MpmtorchRunner, PeerScene, build_peer_scene

LOSS_RTOL = 1e-10
GRAD_RTOL = 1e-8
PEERS = ("warp", "taichi")
DIMS = (2, 3)
DEFAULT_GRIDS = {2: (64, 128), 3: (32, 48)}
BACKEND_LABEL = {"mpmtorch": "mpmtorch (compiled)", "warp": "warp (cpu)", "taichi": "taichi (cpu)"}


def peer_runner(name: str, dim: int = 2):
    """The runner class of a peer for the ``dim``-D scene; ImportError with the install command when the peer is not
    installed."""
    if dim not in DIMS:
        raise ValueError(f"mpmtorch-bench-peers: dim must be one of {DIMS}, got {dim!r}")
    if name == "warp":
        from .warp_peer import WarpRunner, _import_warp
        from .warp_peer3d import WarpRunner3D

        _import_warp()
        return WarpRunner if dim == 2 else WarpRunner3D
    if name == "taichi":
        from .taichi_peer import TaichiRunner, _import_taichi

        _import_taichi()
        return TaichiRunner  # its kernels are written for both dimensions
    raise ValueError(f"mpmtorch-bench-peers: unknown peer {name!r}; choose from {PEERS}")


def available_peers(names: Sequence[str], dim: int = 2) -> tuple[dict, dict]:
    """({name: runner class} of the installed peers for the ``dim``-D scene, {name: why not} of the others)."""
    found, missing = {}, {}
    for name in names:
        try:
            found[name] = peer_runner(name, dim)
        except ImportError as exc:
            missing[name] = str(exc)
    return found, missing


def compare(loss: float, grad: np.ndarray, ref_loss: float, ref_grad: np.ndarray) -> dict:
    """Loss relative difference, gradient relative L2 and cosine against the reference (mpmtorch)."""
    g, r = grad.reshape(-1), ref_grad.reshape(-1)
    rn = float(np.linalg.norm(r))
    cos = float(g @ r / (np.linalg.norm(g) * rn)) if rn > 0 and np.linalg.norm(g) > 0 else float("nan")
    out = {"loss": loss, "loss_mpmtorch": ref_loss, "loss_rel_diff": abs(loss - ref_loss) / abs(ref_loss),
           "grad_rel_l2": float(np.linalg.norm(g - r)) / rn, "grad_cosine": cos}
    out["agrees"] = bool(out["loss_rel_diff"] <= LOSS_RTOL and out["grad_rel_l2"] <= GRAD_RTOL)
    return out


def agreement(scene: PeerScene, peers: dict, threads: int) -> list[dict]:
    """Float64 loss and gradient of each peer against mpmtorch's on ``scene``; one row per peer."""
    ref_loss, ref_grad = MpmtorchRunner(scene, "float64", threads).forward_backward()
    rows = []
    for name, cls in peers.items():
        runner = cls(scene, "float64", threads)
        try:
            loss, grad = runner.forward_backward()
        finally:
            runner.close()
        rows.append({"name": "peers_check", "backend": name, "dim": scene.dim, "grid": scene.n_cells,
                     "n_particles": scene.n, "steps": scene.steps, "dtype": "float64", "loss_rtol": LOSS_RTOL,
                     "grad_rtol": GRAD_RTOL,
                     **compare(loss, grad, ref_loss, ref_grad)})
    return rows


def timing(scene: PeerScene, runners: dict, threads: int, repeats: int, dtype: str = "float32") -> list[dict]:
    """Median forward and forward+backward times of every runner class in ``runners`` on ``scene``, repeats
    round-robin; one row per implementation, mpmtorch first."""
    built = {name: cls(scene, dtype, threads) for name, cls in runners.items()}
    try:
        for r in built.values():  # warm-up: JIT compilation, first-touch allocation
            r.forward()
            r.forward_backward()
        times = {name: {"fwd": [], "fb": []} for name in built}
        for _ in range(repeats):
            for name, r in built.items():
                times[name]["fwd"].append(time_ms(r.forward))
                times[name]["fb"].append(time_ms(r.forward_backward))
    finally:
        for r in built.values():
            r.close()
    rows = []
    T = scene.steps
    for name, t in times.items():
        fwd = statistics.median(w for w, _ in t["fwd"])
        fb = statistics.median(w for w, _ in t["fb"])
        rows.append({"name": "peers", "backend": name, "dim": scene.dim, "n_particles": scene.n,
                     "grid": scene.n_cells, "dtype": dtype, "threads": built[name].threads, "steps": T,
                     "repeats": repeats,
                     "forward_ms": fwd / T, "forward_backward_ms": fb / T,
                     "forward_total_ms": fwd, "forward_backward_total_ms": fb,
                     "forward_cpu_ms": statistics.median(c for _, c in t["fwd"]) / T,
                     "forward_backward_cpu_ms": statistics.median(c for _, c in t["fb"]) / T,
                     "forward_ms_range": [min(w for w, _ in t["fwd"]) / T, max(w for w, _ in t["fwd"]) / T],
                     "forward_backward_ms_range": [min(w for w, _ in t["fb"]) / T, max(w for w, _ in t["fb"]) / T]})
    base = rows[0]
    for r in rows:
        r["forward_vs_mpmtorch"] = r["forward_ms"] / base["forward_ms"]
        r["forward_backward_vs_mpmtorch"] = r["forward_backward_ms"] / base["forward_backward_ms"]
    return rows


def machine() -> dict:
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "load_avg": list(os.getloadavg()), "torch": torch.__version__}


def format_check(rows: list[dict]) -> str:
    lines = [f"float64 agreement with mpmtorch (tolerances: loss rel. diff <= {LOSS_RTOL:g}, gradient rel. L2 <= "
             f"{GRAD_RTOL:g})",
             f"{'peer':<8} {'grid':>5} {'particles':>9} {'steps':>5} {'loss':>14} {'loss rel diff':>13} "
             f"{'grad rel L2':>11} {'grad cosine':>18}  verdict"]
    for r in rows:
        lines.append(f"{r['backend']:<8} {r['grid']:>5} {r['n_particles']:>9} {r['steps']:>5} {r['loss']:>14.8e} "
                     f"{r['loss_rel_diff']:>13.2e} {r['grad_rel_l2']:>11.2e} {r['grad_cosine']:>18.15f}  "
                     f"{'agrees' if r['agrees'] else 'DISAGREES: not timed'}")
    return "\n".join(lines)


def format_timing(rows: list[dict]) -> str:
    head = (f"{'implementation':<20} {'grid':>5} {'particles':>9} {'thr':>3} {'steps':>5} {'fwd ms/step':>11} "
            f"{'f+b ms/step':>11} {'cpu fwd':>8} {'cpu f+b':>8} {'fwd vs mpmtorch':>15} {'f+b vs mpmtorch':>15}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{BACKEND_LABEL[r['backend']]:<20} {r['grid']:>5} {r['n_particles']:>9} {r['threads']:>3} "
                     f"{r['steps']:>5} {r['forward_ms']:>11.3f} {r['forward_backward_ms']:>11.3f} "
                     f"{r['forward_cpu_ms']:>8.3f} {r['forward_backward_cpu_ms']:>8.3f} "
                     f"{r['forward_vs_mpmtorch']:>14.2f}x {r['forward_backward_vs_mpmtorch']:>14.2f}x")
    return "\n".join(lines)


def run(grids: Optional[Sequence[int]] = None, steps: int = 200, threads: int = 1, repeats: int = 5,
        peers: Sequence[str] = PEERS, check_steps: Optional[int] = None, check: bool = True,
        log=print, dim: int = 2) -> tuple[list[dict], list[dict], dict]:
    """(agreement rows, timing rows, missing peers {name: why}) of the whole benchmark on the ``dim``-D scene;
    ``grids`` None: DEFAULT_GRIDS[dim]."""
    if steps < 1 or repeats < 1 or threads < 1:
        raise ValueError(f"mpmtorch-bench-peers: steps, repeats and threads must be >= 1, got {steps}, {repeats}, "
                         f"{threads}")
    found, missing = available_peers(peers, dim)
    grids = DEFAULT_GRIDS[dim] if grids is None else grids
    for name, why in missing.items():
        log(f"{name}: not installed, left out ({why})")
    old_threads = torch.get_num_threads()
    checks, rows = [], []
    try:
        torch.set_num_threads(threads)
        for n_cells in grids:
            agreeing = dict(found)
            if check and found:
                c = agreement(build_peer_scene(dim, int(n_cells), check_steps or steps), found, threads)
                checks += c
                for r in c:
                    if not r["agrees"]:
                        log(f"{r['backend']} DISAGREES with mpmtorch in float64 on grid {n_cells} "
                            f"(loss rel. diff {r['loss_rel_diff']:.2e}, gradient rel. L2 {r['grad_rel_l2']:.2e}): "
                            f"not timed")
                        agreeing.pop(r["backend"])
            rows += timing(build_peer_scene(dim, int(n_cells), steps), {"mpmtorch": MpmtorchRunner, **agreeing},
                           threads, repeats)
    finally:
        torch.set_num_threads(old_threads)
    return checks, rows, missing


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="mpmtorch-bench-peers",
                                 description="mpmtorch against NVIDIA Warp and Taichi on one differentiable MLS-MPM "
                                             "problem: float64 agreement first, then float32 timings side by side.")
    ap.add_argument("--dim", type=int, choices=list(DIMS), default=2,
                    help="2: the disk (default), 3: the ball (mpmtorch.bench.peers.problem)")
    ap.add_argument("--grids", type=int, nargs="+", default=None,
                    help="cells per axis (default: 64 128 in 2D, 32 48 in 3D)")
    ap.add_argument("--steps", type=int, default=200, help="T, steps of the timed rollout")
    ap.add_argument("--threads", type=int, choices=[1, 2], default=1,
                    help="torch.set_num_threads and Taichi's cpu_max_num_threads (Warp's CPU device: always 1)")
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats (>= 5 for the README's medians)")
    ap.add_argument("--peers", nargs="+", choices=list(PEERS), default=list(PEERS))
    ap.add_argument("--check-steps", type=int, default=None, help="steps of the float64 check (default: --steps)")
    ap.add_argument("--no-check", action="store_true", help="skip the float64 agreement check")
    ap.add_argument("--json", action="store_true", help="one JSON object per row (check rows, then timing rows)")
    args = ap.parse_args(argv)
    log = (lambda msg: print(msg, file=sys.stderr)) if args.json else print
    info = machine()
    if not args.json:
        print(f"machine: {info['cpu']}, {info['cores']} cores, load average {', '.join(f'{x:.1f}' for x in info['load_avg'])}; "
              f"torch {info['torch']}, threads {args.threads} (Warp CPU: 1); float32 timings exclude JIT compilation "
              f"(one warm-up forward and forward+backward each)", flush=True)
        if args.dim == 3:
            print("scene: the 3D ball, 8 particles per cell (grid = cells per axis); Taichi's closest rotation is a "
                  "Newton polar decomposition (Taichi 1.7.4 has no reverse mode for its 3D SVD)", flush=True)
    # With --json, stdout holds only the rows: the peers' own start-up lines (Taichi's banner) go to stderr.
    with contextlib.redirect_stdout(sys.stderr) if args.json else contextlib.nullcontext():
        checks, rows, missing = run(args.grids, args.steps, args.threads, args.repeats, args.peers,
                                    args.check_steps, not args.no_check, log, args.dim)
    if args.json:
        for r in checks + rows:
            print(json.dumps({**r, "cpu": info["cpu"], "cores": info["cores"], "load_avg": info["load_avg"]}))
    else:
        if checks:
            print(format_check(checks))
            print()
        print(format_timing(rows))
        print(f"load average at the end: {', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    return 0 if all(r["agrees"] for r in checks) else 1
