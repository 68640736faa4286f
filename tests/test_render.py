"""Rendering: the mass field integrates to the total mass and a single particle renders as the analytic
tensor-product B-spline footprint; colours follow the thresholds; y points up; ellipse splats follow F; overlays,
panels, PNG files and animations (GIF, MP4, TensorBoard tensor)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from mpmtorch import shapes
from mpmtorch.pictures import animation, render

from conftest import DTYPES, ORDERS

ORIGIN = (-0.25, 0.125)
DX = 1.0 / 16.0
RES = (20, 18)


def spline(t: np.ndarray, order: int) -> np.ndarray:
    """The B-spline kernel N(t) written out piece by piece (independent of mpmtorch.ops.reference)."""
    a = np.abs(t)
    if order == 2:
        return np.where(a < 0.5, 0.75 - a ** 2, np.where(a < 1.5, 0.5 * (1.5 - a) ** 2, 0.0))
    return np.where(a < 1.0, 2.0 / 3.0 - a ** 2 + 0.5 * a ** 3, np.where(a < 2.0, (2.0 - a) ** 3 / 6.0, 0.0))


def analytic_single_particle(xp, m, order, pixels_per_cell):
    """rho at pixel centres of one particle: (m / dx^2) sum_ij N(xp - X_i) N(px - X_i) N(yp - Y_j) N(py - Y_j)."""
    ext = render.grid_extent(ORIGIN, DX, RES)
    centres = shapes.pixel_centers(ext, (RES[0] - 1) * pixels_per_cell, (RES[1] - 1) * pixels_per_cell).numpy()
    px, py = centres[..., 0], centres[..., 1]
    nodes_x = ORIGIN[0] + DX * np.arange(RES[0])
    nodes_y = ORIGIN[1] + DX * np.arange(RES[1])
    wx = spline((xp[0] - nodes_x) / DX, order)  # [res_x]
    wy = spline((xp[1] - nodes_y) / DX, order)
    fx = (wx[None, None, :] * spline((px[..., None] - nodes_x) / DX, order)).sum(-1)
    fy = (wy[None, None, :] * spline((py[..., None] - nodes_y) / DX, order)).sum(-1)
    return m / DX ** 2 * fx * fy


@pytest.mark.parametrize("order", ORDERS, ids=["quadratic", "cubic"])
@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
def test_single_particle_is_the_spline_footprint(order, dtype):
    xp = (0.37, 0.61)  # generic position, far from the grid edges
    x = torch.tensor([xp], dtype=dtype)
    m = torch.tensor([0.7], dtype=dtype)
    rho = render.density_field(x, m, ORIGIN, DX, RES, order, pixels_per_cell=4)
    expected = analytic_single_particle(xp, 0.7, order, 4)
    assert rho.shape == expected.shape and rho.dtype == dtype
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    assert np.abs(rho.numpy() - expected).max() <= tol * expected.max()
    # The footprint is centred on the particle: its density-weighted centroid is the particle position.
    centres = shapes.pixel_centers(render.grid_extent(ORIGIN, DX, RES), rho.shape[1], rho.shape[0]).numpy()
    w = rho.double().numpy()
    assert (w[..., None] * centres).sum((0, 1)) / w.sum() == pytest.approx(xp, abs=1e-6)


@pytest.mark.parametrize("order", ORDERS, ids=["quadratic", "cubic"])
def test_mass_field_integrates_to_total_mass(order):
    p = shapes.sample_particles(shapes.heart((0.3, 0.65), 0.6), DX / 2, ppc=4, jitter=0.5, density=2.5)
    for backend in ("compiled", "reference"):
        rho = render.density_field(p.x, p.mass, ORIGIN, DX, RES, order, pixels_per_cell=8, backend=backend)
        pixel_area = (DX / 8) ** 2
        assert float(rho.sum()) * pixel_area == pytest.approx(float(p.mass.sum()), rel=0.01)
    ref = render.density_field(p.x, p.mass, ORIGIN, DX, RES, order, backend="reference")
    comp = render.density_field(p.x, p.mass, ORIGIN, DX, RES, order, backend="compiled")
    assert torch.allclose(ref, comp, rtol=1e-12, atol=1e-12)
    # A body at rest density renders at the rest density inside.
    assert float(rho.max()) == pytest.approx(2.5, rel=0.1)


def test_density_is_differentiable():
    p = shapes.sample_particles(shapes.disk((0.3, 0.6), 0.4), DX)
    x = p.x.clone().requires_grad_(True)
    rho = render.density_field(x, p.mass, ORIGIN, DX, RES)
    (rho ** 2).sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and float(x.grad.abs().sum()) > 0


def test_pixels_whose_stencil_leaves_the_grid_are_zero():
    g = torch.ones(RES, dtype=torch.float64)
    pts = torch.tensor([[ORIGIN[0] + 0.2 * DX, 0.5], [ORIGIN[0] + 0.6 * DX, 0.5],
                        [ORIGIN[0] + (RES[0] - 1.4) * DX, 0.5]], dtype=torch.float64)
    v = render.sample_grid(g, pts, ORIGIN, DX, order=2)
    assert v[0] == 0 and v[1] == pytest.approx(1.0) and v[2] == 0  # partition of unity inside


def test_drop_outside():
    x = torch.tensor([[0.3, 0.6], [5.0, 5.0]], dtype=torch.float64)
    m = torch.ones(2, dtype=torch.float64)
    with pytest.raises(ValueError, match="outside the grid"):
        render.density_field(x, m, ORIGIN, DX, RES)
    rho = render.density_field(x, m, ORIGIN, DX, RES, drop_outside=True)
    assert float(rho.sum()) * (DX / 8) ** 2 == pytest.approx(1.0, rel=0.01)


def test_colors_follow_thresholds():
    f = np.array([[0.0, 0.01, 0.05, 0.29, 0.31, 0.79, 0.81, 3.0]])
    rgb = render.density_to_rgb(f * 2.0, reference_density=2.0)
    c = render.DENSITY_COLORS
    want = [c["zero"], c["zero"], c["low"], c["low"], c["medium"], c["medium"], c["high"], c["high"]]
    assert [tuple(v) for v in rgb[0]] == want
    rgb = render.density_to_rgb(f, 1.0, zero=0.1, low=0.2, high=0.3)
    assert [tuple(v) for v in rgb[0]] == [c["zero"], c["zero"], c["zero"], c["medium"], c["high"], c["high"],
                                          c["high"], c["high"]]
    assert tuple(c["high"])[0] > 200 and tuple(c["medium"])[1] > 150 and tuple(c["low"])[2] > 200
    with pytest.raises(ValueError, match="zero <= low <= high"):
        render.density_to_rgb(f, 1.0, low=0.9, high=0.5)
    with pytest.raises(ValueError, match="reference_density"):
        render.density_to_rgb(f, 0.0)


def test_render_mass_is_y_up_and_colored():
    # A body in the upper half of the grid must appear in the upper rows of the picture.
    p = shapes.sample_particles(shapes.rectangle((0.34, 0.95), (0.8, 0.36)), DX / 2, density=1.0)
    img = render.render_mass(p.x, p.mass, ORIGIN, DX, RES, reference_density=1.0)
    assert img.dtype == np.uint8 and img.shape == ((RES[1] - 1) * 8, (RES[0] - 1) * 8, 3)
    white = (img == 255).all(-1)
    H = img.shape[0]
    assert not white[: H // 3].all() and white[H // 2:].all()
    count = {k: int((img == c).all(-1).sum()) for k, c in render.DENSITY_COLORS.items()}
    # The interior at rest density is red; the edge falls off through green and blue to white.
    assert count["high"] > count["medium"] > 0 and count["high"] > count["low"] > 0
    assert count["zero"] + count["low"] + count["medium"] + count["high"] == white.size
    column = [tuple(v) for v in img[:, img.shape[1] // 2]]
    first = [column.index(tuple(render.DENSITY_COLORS[k])) for k in ("low", "medium", "high")]
    assert first == sorted(first)  # from the top edge inwards: blue, then green, then red


def test_render_points_ellipse_follows_F_and_y_up():
    x = torch.tensor([[0.5, 0.75]], dtype=torch.float64)
    F = torch.tensor([[[2.0, 0.0], [0.0, 0.5]]], dtype=torch.float64)
    img = np.asarray(render.render_points(x, F, extent=(0.0, 0.0, 1.0, 1.0), width=200, radius=0.1))
    ink = ~(img == 255).all(-1)
    rows, cols = np.nonzero(ink)
    assert cols.max() - cols.min() == pytest.approx(2 * 0.2 * 200, abs=3)  # 2 r F00 wide
    assert rows.max() - rows.min() == pytest.approx(2 * 0.05 * 200, abs=3)  # 2 r F11 high
    assert rows.mean() == pytest.approx(50, abs=2) and cols.mean() == pytest.approx(100, abs=2)  # y = 0.75 -> row 50


def test_render_points_values_and_target_overlay():
    x = torch.tensor([[0.25, 0.5], [0.75, 0.5]])
    values = torch.tensor([0.0, 1.0])
    img = np.asarray(render.render_points(x, extent=(0, 0, 1, 1), width=100, radius=0.05, values=values))
    left, right = img[50, 25].astype(int), img[50, 75].astype(int)
    assert left[2] > left[0] and right[0] > right[2]  # low = blue, high = red
    mask = np.zeros((100, 100), dtype=bool)
    mask[:, :50] = True
    img = np.asarray(render.render_points(x, extent=(0, 0, 1, 1), width=100, radius=0.05, target_mask=mask))
    assert not (img[10, 10] == 255).all() and (img[10, 90] == 255).all()  # tinted only where the target is
    assert tuple(img[50, 25]) != tuple(img[50, 75])  # the overlay is translucent over a particle
    tp = torch.tensor([[0.5, 0.9]])
    img = np.asarray(render.render_points(x, extent=(0, 0, 1, 1), width=100, radius=0.05, target_points=tp))
    assert not (img[10, 50] == 255).all()


def test_panel_and_png(tmp_path):
    a = np.zeros((40, 60, 3), dtype=np.uint8)
    b = Image.new("RGB", (30, 20), (255, 0, 0))
    c = np.ones((40, 40), dtype=np.float32)
    pic = render.panel([a, b, c], ["initial", "target", "result"])
    pad = render.PANEL_PAD
    assert pic.width == 60 + 60 + 40 + 4 * pad  # b is scaled to height 40
    assert pic.height > 40 + 2 * pad
    strip = np.asarray(pic)[: pic.height - 40 - pad]
    assert (strip < 128).any()  # the labels are drawn
    f = tmp_path / "sub" / "panel.png"
    render.save_png(pic, f)
    assert np.array_equal(np.asarray(Image.open(f)), np.asarray(pic))
    with pytest.raises(ValueError, match="one label per picture"):
        render.panel([a, b], ["only one"])


def frames(n=4, size=(32, 24)):
    W, H = size
    return [np.full((H, W, 3), 60 * k, dtype=np.uint8) for k in range(n)]


def test_gif(tmp_path):
    f = tmp_path / "anim.gif"
    animation.write_gif(f, frames(), fps=5, size=(16, 12))
    with Image.open(f) as im:
        assert im.n_frames == 4 and im.size == (16, 12) and im.info["duration"] == 200
    with pytest.raises(ValueError, match="fps"):
        animation.write_gif(f, frames(), fps=0)
    with pytest.raises(ValueError, match="at least one frame"):
        animation.write_gif(f, [])


def test_video_tensor():
    v = animation.video_tensor(frames(3) + [Image.new("RGB", (64, 48))])
    assert v.dtype == torch.uint8 and tuple(v.shape) == (1, 4, 3, 24, 32)
    assert int(v[0, 1, 0, 0, 0]) == 60


@pytest.mark.skipif(animation.mp4_available() is None, reason="neither imageio-ffmpeg nor moviepy<2 is installed")
def test_mp4(tmp_path):
    f = tmp_path / "anim.mp4"
    animation.write_mp4(f, frames(5, size=(33, 25)), fps=10)
    data = f.read_bytes()
    assert len(data) > 100 and b"ftyp" in data[:16]


def test_empty_particle_set_renders_blank():
    x, m = torch.zeros(0, 2, dtype=torch.float64), torch.zeros(0, dtype=torch.float64)
    img = render.render_mass(x, m, ORIGIN, DX, RES, reference_density=1.0, drop_outside=True)
    assert img.shape == ((RES[1] - 1) * 8, (RES[0] - 1) * 8, 3) and (img == 255).all()
