"""The peer benchmark's float64 agreement check at a tiny size: Warp and Taichi compute the same loss and dL/dU as
mpmtorch on the peer scene, the 2D disk (a 16-cell grid, 10 steps) and the 3D ball (16 cells, 480 particles, 10
steps). Skips a peer that is not installed (pip install 'mpmtorch[peers]'). No timing is asserted; the 3D command
line is checked to print its timing rows.

Taichi in 3D runs only with MPMTORCH_PEERS_SLOW=1: Taichi 1.7.4 compiles its 3D reverse-mode kernels for about 3
minutes per scene and scalar type on a cold offline cache (mpmtorch/bench/peers/taichi_peer.py says why)."""

from __future__ import annotations

import os

import pytest

from mpmtorch.bench.peers import driver
from mpmtorch.bench.peers.problem import build_peer_scene


@pytest.mark.parametrize("peer", driver.PEERS)
@pytest.mark.parametrize("dim", driver.DIMS)
def test_peer_agrees_with_mpmtorch_in_float64(dim, peer):
    found, missing = driver.available_peers([peer], dim)
    if peer in missing:
        pytest.skip(f"{peer} is not installed: {missing[peer]}")
    if (peer, dim) == ("taichi", 3) and not os.environ.get("MPMTORCH_PEERS_SLOW"):
        pytest.skip("Taichi compiles its 3D gradient kernels for ~3 minutes on a cold cache; MPMTORCH_PEERS_SLOW=1 "
                    "runs this")
    (row,) = driver.agreement(build_peer_scene(dim, 16, 10), found, threads=1)
    assert row["dim"] == dim
    assert row["loss_rel_diff"] <= driver.LOSS_RTOL, row
    assert row["grad_rel_l2"] <= driver.GRAD_RTOL, row
    assert row["grad_cosine"] > 1 - 1e-12, row
    assert row["agrees"]


def test_dim_3_prints_a_timing_row_per_implementation(capsys):
    """``--dim 3`` runs the ball: a float32 timing row for mpmtorch and for each installed peer (Warp; Taichi too
    with MPMTORCH_PEERS_SLOW=1)."""
    peers = list(driver.PEERS) if os.environ.get("MPMTORCH_PEERS_SLOW") else ["warp"]
    found, _ = driver.available_peers(peers, 3)
    code = driver.main(["--dim", "3", "--grids", "12", "--steps", "2", "--repeats", "1", "--no-check",
                        "--peers", *peers])
    out = capsys.readouterr().out
    assert code == 0
    assert "scene: the 3D ball" in out
    n = build_peer_scene(3, 12, 2).n
    for name in ["mpmtorch", *found]:
        rows = [line.split() for line in out.splitlines() if line.startswith(driver.BACKEND_LABEL[name])]
        assert len(rows) == 1, out
        assert rows[0][2:5] == ["12", str(n), "1"], out  # grid, particles, threads


def test_import_runs_no_peer():
    """Importing the benchmark neither imports nor initializes a peer (no ti.init at import)."""
    import subprocess
    import sys

    code = ("import sys, mpmtorch.bench.peers, mpmtorch.bench.peers.warp_peer, mpmtorch.bench.peers.taichi_peer, "
            "mpmtorch.bench.peers.warp_peer3d; "
            "print('warp' in sys.modules, 'taichi' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split() == ["False", "False"], out.stdout + out.stderr
