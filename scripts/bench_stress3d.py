"""Nanoseconds per particle of the 3D fixed-corotated stress op (mpmtorch.kirchhoff_stress: the closest rotation by a
Jacobi SVD of F^T F, mpmtorch/rotation3.h) and of its forward+backward, at each built CPU kernel level, one thread.

    python3 scripts/bench_stress3d.py [--n 20000] [--rounds 5] [--levels baseline avx2]

Each level runs in a fresh interpreter (MPMTORCH_CPU_KERNELS=<level>), the levels taking turns in every round; the
figures are medians over rounds of each round's best of 5 calls, in CPU time of the calling thread. F = I + 0.3 N(0, 1)
entries (random stretches and rotations, farther from rest than a running simulation's F).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

CHILD = r"""
import json, sys, time, torch
import mpmtorch
torch.set_num_threads(1)
n = int(sys.argv[1])
out = {}
for dtype in (torch.float32, torch.float64):
    gen = torch.Generator().manual_seed(0)
    F = (torch.eye(3, dtype=torch.float64) + 0.3 * torch.randn(n, 3, 3, generator=gen, dtype=torch.float64)).to(dtype)
    mu, lam = torch.full((n,), 40.0, dtype=dtype), torch.full((n,), 60.0, dtype=dtype)
    material = torch.zeros(n, dtype=torch.int32)
    G = torch.randn(n, 3, 3, generator=gen, dtype=torch.float64).to(dtype)
    Fl = F.clone().requires_grad_(True)
    def fwd():
        with torch.no_grad():
            mpmtorch.kirchhoff_stress(F, mu, lam, material)
    def fwd_bwd():
        tau = mpmtorch.kirchhoff_stress(Fl, mu, lam, material)
        torch.autograd.grad(tau, Fl, G)
    for name, fn in (("forward", fwd), ("forward_backward", fwd_bwd)):
        fn()
        best = float("inf")
        for _ in range(5):
            t0 = time.thread_time(); fn(); best = min(best, time.thread_time() - t0)
        out[f"{name}_{str(dtype).split('.')[-1]}_ns"] = best / n * 1e9
print(json.dumps(out))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--levels", nargs="+", default=None, help="default: every level this build has")
    args = ap.parse_args()
    from mpmtorch import _build_info
    levels = args.levels or list(_build_info.CPU_LEVELS)
    runs = {level: [] for level in levels}
    for _ in range(args.rounds):
        for level in levels:
            env = dict(os.environ, MPMTORCH_CPU_KERNELS=level)
            done = subprocess.run([sys.executable, "-c", CHILD, str(args.n)], env=env, capture_output=True, text=True)
            if done.returncode != 0:
                sys.exit(f"bench_stress3d: level {level} failed: {done.stderr.strip()[-2000:]}")
            runs[level].append(json.loads(done.stdout.strip().splitlines()[-1]))
    keys = list(runs[levels[0]][0])
    print(f"3D fixed-corotated stress op, {args.n} particles, 1 thread, ns per particle (median of {args.rounds} rounds)")
    print(f"{'level':10s}" + "".join(f"{k[:-3]:>26s}" for k in keys))
    for level in levels:
        print(f"{level:10s}" + "".join(f"{statistics.median(r[k] for r in runs[level]):26.1f}" for k in keys))


if __name__ == "__main__":
    main()
