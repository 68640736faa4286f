"""The peer benchmark's float64 agreement check at a tiny size: Warp and Taichi compute the same loss and dL/dU as
mpmtorch on the peer scene (a 16-cell grid, 10 steps). Skips a peer that is not installed
(pip install 'mpmtorch[peers]'). No timing is asserted."""

from __future__ import annotations

import pytest

from mpmtorch.bench.peers import driver
from mpmtorch.bench.peers.problem import build_scene


@pytest.mark.parametrize("peer", driver.PEERS)
def test_peer_agrees_with_mpmtorch_in_float64(peer):
    found, missing = driver.available_peers([peer])
    if peer in missing:
        pytest.skip(f"{peer} is not installed: {missing[peer]}")
    (row,) = driver.agreement(build_scene(16, 10), found, threads=1)
    assert row["loss_rel_diff"] <= driver.LOSS_RTOL, row
    assert row["grad_rel_l2"] <= driver.GRAD_RTOL, row
    assert row["grad_cosine"] > 1 - 1e-12, row
    assert row["agrees"]


def test_import_runs_no_peer():
    """Importing the benchmark neither imports nor initializes a peer (no ti.init at import)."""
    import subprocess
    import sys

    code = ("import sys, mpmtorch.bench.peers, mpmtorch.bench.peers.warp_peer, mpmtorch.bench.peers.taichi_peer; "
            "print('warp' in sys.modules, 'taichi' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split() == ["False", "False"], out.stdout + out.stderr
