"""Smoke test of the 3D step benchmark (mpmtorch.bench.step3d) at a tiny size: every row key, finite figures."""

from __future__ import annotations

import json
import math

import pytest

from mpmtorch.bench import step3d

pytestmark = pytest.mark.usefixtures("one_thread")


def test_step3d_rows(capsys):
    step3d.main(["--sizes", "8:300", "--steps", "1", "--threads", "1", "--json"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(rows) == 1
    r = rows[0]
    assert r["name"] == "step3d" and r["grid"] == 8 and r["n_particles"] == 300
    for k in ("forward_ms", "forward_backward_ms", "bytes_per_particle_step"):
        assert math.isfinite(r[k]) and r[k] > 0
