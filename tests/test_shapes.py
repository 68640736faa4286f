"""Built-in shapes and the lattice sampler: areas against closed forms, topology of the holes, orientation (y up),
placement, determinism of the jitter, particle constants, and errors."""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
import torch

from mpmtorch import shapes
from mpmtorch.physics.particles import Particles

from conftest import DTYPES

DX = 1.0 / 64.0
PPC = 4


def sampled_area(shape, dx=DX, ppc=PPC, **kw) -> float:
    return shapes.sample_points(shape, dx, ppc, **kw).shape[0] * dx * dx / ppc


def count_components(mask: np.ndarray) -> int:
    """4-connected components of the True pixels of a boolean [H, W] mask (a plain flood fill)."""
    seen = np.zeros_like(mask, dtype=bool)
    H, W = mask.shape
    n = 0
    for r0, c0 in zip(*np.nonzero(mask)):
        if seen[r0, c0]:
            continue
        n += 1
        seen[r0, c0] = True
        todo = deque([(r0, c0)])
        while todo:
            r, c = todo.popleft()
            for rr, cc in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
                if 0 <= rr < H and 0 <= cc < W and mask[rr, cc] and not seen[rr, cc]:
                    seen[rr, cc] = True
                    todo.append((rr, cc))
    return n


@pytest.mark.parametrize("make, expected", [
    (lambda: shapes.disk((0.5, 0.5), 0.5), math.pi * 0.25 ** 2),
    (lambda: shapes.disk((0.5, 0.5), (0.6, 0.3)), math.pi * 0.3 * 0.15),
    (lambda: shapes.ring((0.5, 0.5), 0.6, inner_ratio=0.5), math.pi * (0.3 ** 2 - 0.15 ** 2)),
    (lambda: shapes.square((0.5, 0.5), 0.5), 0.25),
    (lambda: shapes.rectangle((0.4, 0.6), (0.5, 0.25)), 0.125),
    (lambda: shapes.star((0.5, 0.5), 0.6, points=5, inner_ratio=0.4), 5 * 0.3 * 0.12 * math.sin(math.pi / 5)),
    (lambda: shapes.disk_with_holes((0.5, 0.5), 0.6, holes=3, hole_ratio=0.2), math.pi * 0.3 ** 2 * (1 - 3 * 0.04)),
], ids=["disk", "ellipse", "ring", "square", "rectangle", "star", "holes3"])
def test_area_matches_closed_form(make, expected):
    s = make()
    assert s.area == pytest.approx(expected, rel=1e-9)
    assert sampled_area(s) == pytest.approx(expected, rel=0.02)


def test_heart_area_matches_its_polygon_and_is_plausible():
    s = shapes.heart((0.5, 0.5), 0.5)
    assert sampled_area(s) == pytest.approx(s.area, rel=0.02)
    xmin, ymin, xmax, ymax = s.bbox
    assert 0.5 * (xmax - xmin) * (ymax - ymin) < s.area < (xmax - xmin) * (ymax - ymin)


@pytest.mark.parametrize("k", [0, 1, 2, 3, 5])
def test_disk_with_holes_has_k_holes(k):
    s = shapes.disk_with_holes((0.5, 0.5), 0.8, holes=k)
    mask = shapes.rasterize(s, (0.0, 0.0, 1.0, 1.0), 160, 160)
    assert count_components(mask) == 1  # the body is one piece
    assert count_components(~mask) == 1 + k  # the outside plus one region per hole


def test_ring_is_genus_one_and_star_is_one_piece():
    box = (0.0, 0.0, 1.0, 1.0)
    ring = shapes.rasterize(shapes.ring((0.5, 0.5), 0.8, 0.5), box, 120, 120)
    assert count_components(ring) == 1 and count_components(~ring) == 2
    star = shapes.rasterize(shapes.star((0.5, 0.5), 0.8), box, 120, 120)
    assert count_components(star) == 1 and count_components(~star) == 1


def test_orientation_y_up():
    # The star's first tip points to +y; the heart's tip points to -y; the rasterized mask has row 0 at the top.
    box = (0.0, 0.0, 1.0, 1.0)
    star = shapes.star((0.5, 0.5), 0.8)
    assert bool(star.contains(torch.tensor([[0.5, 0.88]]))) and not bool(star.contains(torch.tensor([[0.5, 0.12]])))
    assert star.bbox[3] == pytest.approx(0.9) and star.bbox[1] > 0.1
    heart = shapes.heart((0.5, 0.5), 0.8)
    mask = shapes.rasterize(heart, box, 100, 100)
    rows = np.nonzero(mask[:, 50])[0]
    top_row_width = mask[rows[0] + 5].sum()
    bottom_row_width = mask[rows[-1] - 5].sum()
    assert top_row_width > bottom_row_width  # lobes near the top of the picture, tip near the bottom
    half = shapes.rectangle((0.5, 0.75), (1.0, 0.5))
    m = shapes.rasterize(half, box, 10, 10)
    assert m[:5].all() and not m[5:].any()


def test_text_shape():
    s = shapes.text("HI", center=(0.5, 0.5), size=(0.6, 0.3))
    xmin, ymin, xmax, ymax = s.bbox
    assert xmax - xmin <= 0.6 + 1e-12 and ymax - ymin <= 0.3 + 1e-12
    assert (xmax - xmin) == pytest.approx(0.6) or (ymax - ymin) == pytest.approx(0.3)
    mask = shapes.rasterize(s, s.bbox, 200, 100)
    assert count_components(mask) == 2  # H and I
    p = shapes.sample_particles(s, DX / 2)
    assert p.n > 0 and sampled_area(s, DX / 2) == pytest.approx(s.area, rel=0.05)


def test_text_errors(tmp_path):
    with pytest.raises(ValueError, match="visible character"):
        shapes.text("   ")
    with pytest.raises(ValueError, match="cannot load font"):
        shapes.text("A", font=tmp_path / "no_such_font.ttf")


@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
def test_sample_particles_constants(dtype):
    s = shapes.disk((0.5, 0.5), 0.5)
    p = shapes.sample_particles(s, DX, ppc=4, density=3.0, E=2.0e3, nu=0.25, material=2, dtype=dtype)
    assert isinstance(p, Particles) and p.x.dtype == dtype and p.mass.dtype == dtype
    vol = DX * DX / 4
    assert torch.all(p.vol == torch.tensor(vol, dtype=dtype))
    assert torch.all(p.mass == torch.tensor(3.0 * vol, dtype=dtype))
    assert torch.all(p.E == 2.0e3) and torch.all(p.nu == torch.tensor(0.25, dtype=dtype))
    assert p.material.dtype == torch.int64 and torch.all(p.material == 2)
    assert bool(s.contains(p.x).all())
    # Total mass ~ density * area.
    assert float(p.mass.sum()) == pytest.approx(3.0 * s.area, rel=0.02)
    # ppc = 4 on a lattice aligned to the grid: exactly 4 particles in every interior cell.
    cells = torch.floor(p.x.double() / DX).to(torch.int64)
    _, counts = torch.unique(cells[:, 0] * 1000 + cells[:, 1], return_counts=True)
    assert int(counts.max()) == 4


def test_jitter_is_deterministic_and_bounded():
    s = shapes.square((0.5, 0.5), 0.5)
    a = shapes.sample_points(s, DX, 4, jitter=0.5, seed=7)
    b = shapes.sample_points(s, DX, 4, jitter=0.5, seed=7)
    c = shapes.sample_points(s, DX, 4, jitter=0.5, seed=8)
    assert torch.equal(a, b)
    assert not torch.equal(a, c) or a.shape != c.shape
    h = DX / 2
    lattice = (torch.round(a / h - 0.5) + 0.5) * h
    assert float((a - lattice).abs().max()) <= 0.25 * h + 1e-12
    assert float((a - lattice).abs().max()) > 0.1 * h
    assert bool(s.contains(a).all())


def test_target_point_cloud_matches_sampler():
    s = shapes.heart((0.5, 0.5), 0.5)
    x = shapes.sample_points(s, DX, 4, dtype=torch.float32)
    assert x.dtype == torch.float32 and x.shape[1] == 2
    assert torch.equal(x, shapes.sample_particles(s, DX, 4, dtype=torch.float32).x)


def test_non_square_ppc_density():
    s = shapes.square((0.5, 0.5), 0.5)
    for ppc in (2, 9):
        assert sampled_area(s, ppc=ppc) == pytest.approx(0.25, rel=0.03)


def test_placed_moves_and_scales():
    s = shapes.star((0.5, 0.5), 0.4)
    t = s.placed((2.0, 3.0), 0.8)
    assert t.area == pytest.approx(4 * s.area)
    pts = torch.tensor([[0.5, 0.68], [0.5, 0.5]])
    assert torch.equal(s.contains(pts), t.contains((pts - 0.5) * 2 + torch.tensor([2.0, 3.0])))


def test_sampler_errors():
    s = shapes.disk((0.5, 0.5), 0.01)
    with pytest.raises(ValueError, match="no lattice point"):
        shapes.sample_particles(s, 0.5)
    with pytest.raises(ValueError, match="dx must be"):
        shapes.sample_particles(s, -1.0)
    with pytest.raises(ValueError, match="jitter"):
        shapes.sample_points(s, 0.01, jitter=2.0)
    with pytest.raises(ValueError, match="nu"):
        shapes.sample_particles(s, 0.001, nu=0.5)
    with pytest.raises(ValueError, match="lattice points"):
        shapes.sample_points(shapes.disk((0, 0), 1.0), 1e-6)
    with pytest.raises(ValueError, match="inner_ratio"):
        shapes.ring(inner_ratio=1.2)
    with pytest.raises(ValueError, match="overlap"):
        shapes.disk_with_holes(holes=4, hole_ratio=0.45)
    with pytest.raises(ValueError, match="size"):
        shapes.disk(size=-1.0)
    with pytest.raises(ValueError, match=r"\[M, 2\]"):
        shapes.disk().contains(torch.zeros(3, 3))
