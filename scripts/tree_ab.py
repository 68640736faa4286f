"""A/B of two built source trees in one run: each round runs one child process per tree (their order alternated), and
each child times the stress op and the peer scene's forward+backward in float32 and float64, one thread.

    python3 scripts/tree_ab.py BASE NEW [--dim 3] [--grid 32] [--rounds 7] [--steps N]

BASE and NEW are checkouts built in place (`python3 setup.py build_ext --inplace`, e.g. BASE a `git worktree` of the
commit before a change); each child imports mpmtorch from its tree through PYTHONPATH. The stress op (mpmtorch.
kirchhoff_stress, fixed-corotated, 20,000 particles, F = I + 0.1 N(0, 1)) is the best of 9 calls in thread CPU time, in
ns a particle; forward+backward is the best of 2 rollouts after a warm-up, in ms a step. Printed: each figure's
median over the rounds for both trees, the median and range of the per-round ratios new / base, and float64 /
float32 of forward+backward in each tree. Rounds, not single runs, because the machine is shared: a ratio within a
round is what compares.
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
from mpmtorch.bench.peers.problem import MpmtorchRunner, build_peer_scene
torch.set_num_threads(1)
dim, grid, steps = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
out = {"file": mpmtorch.__file__}
n = 20000
for dtype in (torch.float32, torch.float64):
    gen = torch.Generator().manual_seed(0)
    eye = torch.eye(dim, dtype=torch.float64)
    F = (eye + 0.1 * torch.randn(n, dim, dim, generator=gen, dtype=torch.float64)).to(dtype)
    mu, lam = torch.full((n,), 40.0, dtype=dtype), torch.full((n,), 60.0, dtype=dtype)
    material = torch.zeros(n, dtype=torch.int32)
    best = float("inf")
    for _ in range(9):
        t0 = time.thread_time()
        mpmtorch.kirchhoff_stress(F, mu, lam, material)
        best = min(best, time.thread_time() - t0)
    out["stress ns " + str(dtype)[6:]] = best / n * 1e9
for dt in ("float32", "float64"):
    r = MpmtorchRunner(build_peer_scene(dim, grid, steps), dt, 1)
    r.forward_backward()
    best = float("inf")
    for _ in range(2):
        t0 = time.perf_counter()
        r.forward_backward()
        best = min(best, time.perf_counter() - t0)
    out["f+b ms " + dt] = best / steps * 1e3
print(json.dumps(out))
"""


def run_child(tree: str, dim: int, grid: int, steps: int) -> dict:
    env = dict(os.environ, PYTHONPATH=os.path.abspath(tree))
    done = subprocess.run([sys.executable, "-c", CHILD, str(dim), str(grid), str(steps)], env=env, cwd=os.sep,
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"the child for {tree} failed (exit {done.returncode}); it printed:\n{done.stderr[-2000:]}")
    out = json.loads(done.stdout.strip().splitlines()[-1])
    want = os.path.join(os.path.abspath(tree), "mpmtorch")
    if not out.pop("file").startswith(want + os.sep):
        raise RuntimeError(f"the child for {tree} imported mpmtorch from elsewhere; build the tree in place first "
                           f"(python3 setup.py build_ext --inplace)")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("base", help="the tree to compare against (built in place)")
    parser.add_argument("new", help="the changed tree (built in place)")
    parser.add_argument("--dim", type=int, choices=(2, 3), default=3)
    parser.add_argument("--grid", type=int, default=32, help="cells per axis of the peer scene (default 32)")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--steps", type=int, default=None, help="steps a rollout (default 200 in 2D, 100 in 3D)")
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.grid < 8 or (args.steps is not None and args.steps < 1):
        parser.error("--rounds and --steps must be >= 1 and --grid >= 8")
    steps = args.steps or (200 if args.dim == 2 else 100)
    for tree in (args.base, args.new):
        if not os.path.isdir(os.path.join(tree, "mpmtorch")):
            parser.error(f"{tree} is not a source tree of mpmtorch (no mpmtorch/ folder in it)")
    res: dict[str, list[dict]] = {"base": [], "new": []}
    trees = {"base": args.base, "new": args.new}
    for i in range(args.rounds):
        for name in ("base", "new") if i % 2 == 0 else ("new", "base"):
            res[name].append(run_child(trees[name], args.dim, args.grid, steps))
    print(f"{args.dim}D, {args.grid} cells, {steps} steps, 1 thread, {args.rounds} rounds (base {args.base}, new "
          f"{args.new})")
    for key in res["base"][0]:
        b, n = [r[key] for r in res["base"]], [r[key] for r in res["new"]]
        ratios = sorted(y / x for x, y in zip(b, n))
        print(f"  {key:18s} base {statistics.median(b):9.3f}  new {statistics.median(n):9.3f}  new / base "
              f"{statistics.median(ratios):.3f} (rounds {ratios[0]:.3f}-{ratios[-1]:.3f})")
    for name in ("base", "new"):
        r64 = statistics.median(r["f+b ms float64"] / r["f+b ms float32"] for r in res[name])
        print(f"  float64 / float32 forward+backward, {name}: {r64:.3f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
