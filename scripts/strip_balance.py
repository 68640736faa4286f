"""How evenly can two threads share the scatter passes of the benchmark scenes? For each scene, and each way of
cutting the grid into bins 3 nodes wide (strips along axis 0, as csrc/cpu/strip_schedule.h cuts 2D grids; along axes
0 and 1; along all three, as it cuts 3D grids), the share of each phase's particles left on the busier of two
threads, when the bins of a phase go to the threads in contiguous runs cut at the first bin boundary past half the
particles (the schedule until session 10), in contiguous runs cut at the boundary nearest to half (its `runs` now),
or dealt largest first to the emptier thread (balances best, but measured slower: the bins of a thread no longer lie
side by side). 50% is an even split; a pass can run at most 1 / share times faster on two threads than on one.

Initial positions only (the quadratic B-spline's first stencil node, floor(x / dx - 0.5)); the bodies barely move in
the benchmarks' 20-100 steps.

    python3 scripts/strip_balance.py
"""
from __future__ import annotations

import numpy as np

from mpmtorch.bench.peers.problem import build_peer_scene
from mpmtorch.bench.step3d import ball_scene

WIDTH = 3  # the quadratic stencil's width: bins whose indices differ by 2 share no node


def runs_share(sizes: list, nearest: bool, tasks: int = 2) -> float:
    """Contiguous runs: run t ends at the first bin boundary whose preceding particles reach (t + 1) / tasks of the
    phase's, or (nearest) at the boundary nearest to that share: StripSchedule::runs."""
    total, bounds, before, t = sum(sizes), [0], 0, 1
    for k, size in enumerate(sizes):
        while t < tasks and ((2 * before + size) * tasks >= 2 * t * total if nearest else before * tasks >= t * total):
            bounds.append(k)
            t += 1
        before += size
    bounds += [len(sizes)] * (tasks + 1 - len(bounds))
    return max(sum(sizes[bounds[i]:bounds[i + 1]]) for i in range(tasks)) / total


def dealt_share(sizes: list, tasks: int = 2) -> float:
    """Largest bin first, each to the task with the fewest particles so far."""
    load = [0] * tasks
    for size in sorted(sizes, key=lambda s: -s):
        load[load.index(min(load))] += size
    return max(load) / sum(sizes)


def phase_sizes(base: np.ndarray, axes: int) -> list:
    """Per phase, the particle counts of its non-empty bins in bin order."""
    index = [base[:, a] // WIDTH for a in range(axes)]
    phases = []
    for phase in range(2 ** axes):
        parity = [(phase >> (axes - 1 - a)) & 1 for a in range(axes)]
        keep = np.logical_and.reduce([index[a] % 2 == parity[a] for a in range(axes)])
        key = sum(index[a][keep] * 10_000 ** (axes - 1 - a) for a in range(axes))
        phases.append(list(np.unique(key, return_counts=True)[1]))
    return phases


def main() -> None:
    scenes = []
    for cells in (64, 128):
        scene = build_peer_scene(2, cells, 1)
        # (bench.step's disk is the same: mpmtorch.bench.scenes.disk_particles)
        scenes.append((f"peer disk {cells}² ({len(scene.x)} particles)", scene.x, scene.dx))
    for cells in (32, 48):
        scene = build_peer_scene(3, cells, 1)
        scenes.append((f"peer ball {cells}³ ({len(scene.x)} particles)", scene.x, scene.dx))
    for cells, n in ((32, 3648), (48, 12568)):
        grid, body = ball_scene(cells, n)
        scenes.append((f"bench.step3d ball {cells}³ ({n} particles)", body.x.numpy(), grid.dx))
    for name, x, dx in scenes:
        base = np.floor(np.asarray(x, dtype=np.float64) / dx - 0.5).astype(np.int64)
        cuts = ((1, "strips (axis 0)"),) if base.shape[1] == 2 else (
            (1, "strips (axis 0)"), (2, "bins (axes 0, 1)"), (3, "bins (axes 0, 1, 2)"))
        for axes, cut in cuts:
            phases = phase_sizes(base, axes)
            old = " ".join(f"{100 * runs_share(p, False):.1f}%" for p in phases)
            nearest = " ".join(f"{100 * runs_share(p, True):.1f}%" for p in phases)
            dealt = " ".join(f"{100 * dealt_share(p):.1f}%" for p in phases)
            bins = "/".join(str(len(p)) for p in phases)
            print(f"{name}, {cut}: bins per phase {bins}; busier thread's share, runs (until session 10): {old}; "
                  f"runs (nearest cut): {nearest}; dealt: {dealt}")


if __name__ == "__main__":
    main()
