"""3D pictures: projected density (mass conservation, rotational symmetry of a sphere, the hole of a torus), views,
lit points (normals, z-buffer) and turntables."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mpmtorch.pictures import render3d as r3
from mpmtorch.pictures.animation import write_gif
from mpmtorch.pictures.render import DENSITY_COLORS
from mpmtorch.shapes import solids

DX = 1.0 / 24
CENTER = (0.5, 0.5, 0.5)
HALF = 0.45
PIX = 72


@pytest.fixture(scope="module")
def ball():
    return solids.sample_particles_3d(solids.sphere(CENTER, 0.3), DX, ppc=8)


@pytest.fixture(scope="module")
def ring():
    return solids.sample_particles_3d(solids.torus(CENTER, 0.25, 0.1, axis="z"), DX, ppc=8)


def sigma(p, view, backend="compiled"):
    return r3.projected_density(p.x, p.mass, view, dx=DX, center=CENTER, half_width=HALF, pixels=PIX,
                                backend=backend)


def test_projected_density_integrates_to_the_mass(ball):
    s = sigma(ball, "front")
    pixel_area = (2 * HALF / PIX) ** 2
    assert float(s.sum()) * pixel_area == pytest.approx(float(ball.mass.sum()), rel=1e-3)
    # the centre column of a ball of radius r has 2 r of rest density
    rest = float(ball.mass[0] / ball.vol[0])
    assert float(s[PIX // 2, PIX // 2]) == pytest.approx(2 * 0.3 * rest, rel=0.05)


def test_sphere_projection_is_rotationally_symmetric(ball):
    views = ["front", "side", "top", r3.turntable_view(37.0, 23.0)]
    pics = [sigma(ball, v).numpy() for v in views]
    peak = max(float(p.max()) for p in pics)
    for p in pics[1:]:  # every view of a ball is the same picture
        assert np.abs(p - pics[0]).max() < 0.05 * peak
    # ... and each is radially symmetric: within each ring of pixel radii the density varies little
    c = (np.arange(PIX) + 0.5) * (2 * HALF / PIX) - HALF
    rad = np.hypot(*np.meshgrid(c, c, indexing="xy"))
    for p in pics:
        for r0 in np.arange(0.0, 0.2, 0.02):
            sel = (rad >= r0) & (rad < r0 + 0.02)
            assert p[sel].std() < 0.03 * peak, r0
    # the profile follows the chord length 2 sqrt(R^2 - r^2) of the ball
    rest = float(ball.mass[0] / ball.vol[0])
    sel = rad < 0.2
    chord = 2 * np.sqrt(0.3 ** 2 - rad[sel] ** 2) * rest
    assert np.abs(pics[0][sel] - chord).max() < 0.06 * peak


def test_torus_center_is_empty_and_differs_from_sphere(ball, ring):
    s = sigma(ring, "front").numpy()  # looking down the torus axis
    rgb = r3.render_density_3d(ring.x, ring.mass, "front", dx=DX, center=CENTER, half_width=HALF, pixels=PIX)
    assert float(s[PIX // 2, PIX // 2]) == 0.0
    assert tuple(rgb[PIX // 2, PIX // 2]) == DENSITY_COLORS["zero"]
    ball_rgb = r3.render_density_3d(ball.x, ball.mass, "front", dx=DX, center=CENTER, half_width=HALF, pixels=PIX)
    assert tuple(ball_rgb[PIX // 2, PIX // 2]) != DENSITY_COLORS["zero"]
    # along the tube the column is densest at radius R: the ring of maxima sits at 0.25
    c = (np.arange(PIX) + 0.5) * (2 * HALF / PIX) - HALF
    row = s[PIX // 2]
    assert abs(abs(c[int(np.argmax(row))]) - 0.25) < 2 * (2 * HALF / PIX)
    # seen edge-on the torus is a flat band: nothing above the tube
    side = sigma(ring, "top").numpy()
    top_rows = np.abs(c) > 0.1 + 3.2 * DX  # the tube plus two quadratic B-spline reaches
    assert float(side[top_rows].max()) == 0.0


def test_reference_backend_agrees(ball):
    torch.testing.assert_close(sigma(ball, "top", "reference"), sigma(ball, "top"), rtol=1e-9, atol=1e-9)


def test_projected_density_is_differentiable():
    p = solids.sample_particles_3d(solids.sphere(CENTER, 0.1), DX, ppc=1)
    x = p.x.clone().requires_grad_(True)
    m = p.mass.clone().requires_grad_(True)
    s = r3.projected_density(x, m, "front", dx=DX, center=CENTER, half_width=HALF, pixels=32)
    s.sum().backward()
    assert torch.isfinite(x.grad).all() and float(m.grad.abs().sum()) > 0


def test_views_panel_and_points(ball, ring):
    img = r3.render_views_3d(ring.x, ring.mass, dx=DX, center=CENTER, half_width=HALF, pixels=PIX)
    assert img.size[0] > 3 * PIX and img.size[1] > PIX
    pic = r3.render_points_3d(ball.x, ball.mass, "front", dx=DX, center=CENTER, half_width=HALF, pixels=PIX)
    assert pic.shape == (PIX, PIX, 3)
    covered = (pic != 255).any(-1)
    # the disc covers about pi 0.3^2 of the picture's (2 HALF)^2
    assert covered.mean() == pytest.approx(math.pi * 0.09 / (2 * HALF) ** 2, rel=0.15)
    # lit from the upper left: the upper-left of the ball is brighter than the lower-right
    q = PIX // 2
    lum = pic.astype(float).sum(-1)
    ul = lum[q - 12:q - 4, q - 12:q - 4].mean()
    lr = lum[q + 4:q + 12, q + 4:q + 12].mean()
    assert ul > lr + 30
    # the torus seen along its axis shows its hole
    tp = r3.render_points_3d(ring.x, ring.mass, "front", dx=DX, center=CENTER, half_width=HALF, pixels=PIX)
    assert tuple(tp[q, q]) == (255, 255, 255)


def test_normals_point_outward(ball):
    n = r3.point_normals(ball.x, ball.mass, DX)
    d = ball.x - torch.tensor(CENTER, dtype=torch.float64)
    surface = d.norm(dim=1) > 0.3 - DX
    cos = (n[surface] * d[surface] / d[surface].norm(dim=1, keepdim=True)).sum(1)
    assert float(cos.mean()) > 0.95


def test_turntable_gif(tmp_path, ring):
    frames = r3.turntable_frames(ring.x, ring.mass, dx=DX, frames=4, pixels=48)
    assert len(frames) == 4 and all(f.shape == (48, 48, 3) for f in frames)
    assert not np.array_equal(frames[0], frames[1])  # the torus turns
    write_gif(tmp_path / "t.gif", frames, fps=4)
    assert (tmp_path / "t.gif").stat().st_size > 0
    lit = r3.turntable_frames(ring.x, ring.mass, dx=DX, frames=2, pixels=48, kind="points")
    assert len(lit) == 2


def test_errors(ball):
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        r3.projected_density(torch.zeros(4, 2), torch.ones(4), dx=DX)
    with pytest.raises(ValueError, match="view"):
        r3.view_rotation("diagonal")
    with pytest.raises(ValueError, match="rotation"):
        r3.view_rotation(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="kind"):
        r3.turntable_frames(ball.x, ball.mass, dx=DX, kind="wire")
