"""Metrics: IoU (masks and rendered particle sets), ejected mass fraction (shape and mask targets), and the
Chamfer distance (exact nearest neighbours against brute force, chunking, both conventions, gradients)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mpmtorch import shapes
from mpmtorch.pictures import metrics, render

from conftest import DTYPES

ORIGIN = (0.0, 0.0)
DX = 1.0 / 32.0
RES = (33, 33)
BOX = (0.0, 0.0, 1.0, 1.0)


def test_iou_of_masks():
    a = np.zeros((20, 20), dtype=bool)
    a[:10] = True
    b = np.zeros_like(a)
    b[10:] = True
    assert metrics.iou(a, a) == 1.0
    assert metrics.iou(a, b) == 0.0
    c = np.zeros_like(a)
    c[5:15] = True
    assert metrics.iou(a, c) == pytest.approx(1 / 3)
    assert metrics.iou(np.zeros_like(a), np.zeros_like(a)) == 1.0
    assert metrics.iou(torch.from_numpy(a), torch.from_numpy(c)) == pytest.approx(1 / 3)
    with pytest.raises(ValueError, match="same shape"):
        metrics.iou(a, a[:10])
    with pytest.raises(TypeError, match="boolean"):
        metrics.iou(a.astype(np.float32), a)


def test_mass_iou_of_point_sets():
    disk = shapes.disk((0.5, 0.5), 0.5)
    p = shapes.sample_particles(disk, DX, ppc=4)
    assert metrics.mass_iou(p.x, p.mass, p.x, p.mass, ORIGIN, DX, RES) == 1.0
    # The mask at half the rest density is the disk itself, up to the pixel size and the spline's smoothing.
    mask = metrics.mass_mask(p.x, p.mass, ORIGIN, DX, RES, reference_density=1.0)
    ext = render.grid_extent(ORIGIN, DX, RES)
    target = shapes.rasterize(disk, ext, mask.shape[1], mask.shape[0])
    assert metrics.iou(mask, target) > 0.97
    left = shapes.sample_particles(shapes.square((0.25, 0.5), 0.3), DX)
    right = shapes.sample_particles(shapes.square((0.75, 0.5), 0.3), DX)
    assert metrics.mass_iou(left.x, left.mass, right.x, right.mass, ORIGIN, DX, RES) == 0.0


def test_ejected_fraction_shape_target():
    target = shapes.square((0.5, 0.5), 0.5)
    inside = shapes.sample_particles(target, DX)
    assert metrics.ejected_fraction(inside.x, inside.mass, target) == 0.0
    # Shift by half the square's width: half of the mass leaves the target.
    moved = inside.x + torch.tensor([0.25, 0.0], dtype=inside.x.dtype)
    assert metrics.ejected_fraction(moved, inside.mass, target) == pytest.approx(0.5, abs=0.02)
    heavy = inside.mass.clone()
    heavy[moved[:, 0] > 0.75] *= 3.0  # mass-weighted, not a count
    assert metrics.ejected_fraction(moved, heavy, target) == pytest.approx(0.75, abs=0.02)


def test_ejected_fraction_mask_target():
    target = shapes.disk((0.5, 0.5), 0.6)
    mask = shapes.rasterize(target, BOX, 200, 200)
    inside = shapes.sample_particles(shapes.disk((0.5, 0.5), 0.55), DX)
    assert metrics.ejected_fraction(inside.x, inside.mass, mask, extent=BOX) == 0.0
    half = inside.x.clone()
    half[half[:, 0] > 0.5, 0] += 2.0  # the right half flies off the picture entirely
    assert metrics.ejected_fraction(half, inside.mass, mask, extent=BOX) == pytest.approx(0.5, abs=0.02)
    with pytest.raises(ValueError, match="extent"):
        metrics.ejected_fraction(half, inside.mass, mask)


def brute_chamfer(a, b, squared=True):
    d = ((a[:, None, :].double() - b[None, :, :].double()) ** 2).sum(-1)
    if not squared:
        d = d.sqrt()
    return float(d.min(1).values.mean() + d.min(0).values.mean())


@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
def test_chamfer_identical_is_zero(dtype):
    a = torch.rand(500, 2, dtype=dtype, generator=torch.Generator().manual_seed(0))
    assert float(metrics.chamfer_distance(a, a.clone())) == 0.0
    assert float(metrics.chamfer_distance(a, a.clone(), squared=False)) == 0.0
    perm = a[torch.randperm(500, generator=torch.Generator().manual_seed(1))]
    assert float(metrics.chamfer_distance(a, perm)) == 0.0


@pytest.mark.parametrize("case", ["uniform", "clustered", "far", "collinear", "duplicates"])
def test_chamfer_matches_brute_force(case):
    g = torch.Generator().manual_seed(3)
    a = torch.rand(700, 2, generator=g, dtype=torch.float64)
    b = torch.rand(400, 2, generator=g, dtype=torch.float64)
    if case == "clustered":
        a = 0.5 + 0.01 * torch.randn(700, 2, generator=g, dtype=torch.float64)
    elif case == "far":
        b = b + 10.0
    elif case == "collinear":
        b[:, 1] = 0.5
    elif case == "duplicates":
        b = torch.cat([b[:5]] * 80)
    for squared in (True, False):
        for chunk in (metrics.CHAMFER_CHUNK_ELEMENTS, 4099):
            got = float(metrics.chamfer_distance(a, b, squared=squared, chunk_elements=chunk))
            assert got == pytest.approx(brute_chamfer(a, b, squared), rel=1e-12, abs=1e-15)


def test_chamfer_large_in_small_chunks():
    # 2e4 x 2e4 pairs with a chunk of 1e4 candidate pairs: memory never holds the full distance matrix.
    g = torch.Generator().manual_seed(4)
    a = torch.rand(20000, 2, generator=g, dtype=torch.float64)
    b = a + 1e-3 * torch.randn(20000, 2, generator=g, dtype=torch.float64)
    cd = float(metrics.chamfer_distance(a, b, chunk_elements=10_000))
    assert 0 < cd <= 2 * 2 * 1e-6 * 1.2  # each point has its partner within the noise, so CD <= 2 E|noise|^2


def test_chamfer_gradient():
    g = torch.Generator().manual_seed(5)
    a = torch.rand(50, 2, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.rand(60, 2, generator=g, dtype=torch.float64)
    metrics.chamfer_distance(a, b).backward()
    with torch.no_grad():
        d = ((a[:, None] - b[None]) ** 2).sum(-1)
    i, j = d.argmin(1), d.argmin(0)
    expected = 2 * (a.detach() - b[i]) / 50
    np.add.at(expected.numpy(), j.numpy(), (2 * (a.detach()[j] - b) / 60).numpy())
    assert torch.allclose(a.grad, expected, rtol=1e-12, atol=1e-14)
    c = a.detach().clone().requires_grad_(True)
    metrics.chamfer_distance(c, c.detach().clone(), squared=False).backward()
    assert torch.isfinite(c.grad).all() and float(c.grad.abs().max()) == 0.0


def test_chamfer_errors():
    with pytest.raises(ValueError, match="non-empty"):
        metrics.chamfer_distance(torch.zeros(0, 2), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="same dimension"):
        metrics.chamfer_distance(torch.zeros(2, 2), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="dtype"):
        metrics.chamfer_distance(torch.zeros(2, 2), torch.zeros(3, 2, dtype=torch.float64))
