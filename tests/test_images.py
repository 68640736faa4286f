"""Images -> shapes -> particles: masks by alpha and by luminance, inversion, placement with the aspect kept,
particle counts, GIF/JPEG input, and every refused file (not an image, truncated, too large, bomb, empty, full)."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from PIL import Image, ImageDraw

from mpmtorch import shapes
from mpmtorch.shapes import images

DX = 1.0 / 64.0
PPC = 4


def disk_picture(size=(200, 100), mode="L", radius=40, ink=0, paper=255):
    """A filled circle of ``radius`` pixels in a ``size = (W, H)`` picture, centred."""
    img = Image.new(mode, size, paper)
    W, H = size
    ImageDraw.Draw(img).ellipse([W / 2 - radius, H / 2 - radius, W / 2 + radius, H / 2 + radius], fill=ink)
    return img


def png_header_only(path, width, height):
    """A PNG whose header claims width x height pixels but carries no pixel data."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b""))


def test_luminance_png_to_particles(tmp_path):
    f = tmp_path / "disk.png"
    disk_picture().save(f)
    s = images.image_shape(f, center=(0.5, 0.5), size=0.4)
    # Cropped to the disk (80 x 80 px) and fit into the 0.4 box: a disk of diameter 0.4.
    xmin, ymin, xmax, ymax = s.bbox
    assert (xmax - xmin, ymax - ymin) == (pytest.approx(0.4), pytest.approx(0.4))
    area = np.pi * 0.2 ** 2
    assert s.area == pytest.approx(area, rel=0.03)
    p = shapes.sample_particles(s, DX, ppc=PPC, density=2.0)
    expected = area * PPC / DX ** 2
    assert abs(p.n - expected) < 0.03 * expected
    assert float(p.x[:, 0].min()) >= xmin and float(p.x[:, 0].max()) <= xmax
    assert float(p.x[:, 1].min()) >= ymin and float(p.x[:, 1].max()) <= ymax
    assert float(p.mass.sum()) == pytest.approx(2.0 * p.n * DX ** 2 / PPC)


def test_alpha_png_and_aspect(tmp_path):
    # A transparent picture with an opaque 60 x 20 bar: alpha decides, and the bar keeps its 3:1 aspect.
    img = Image.new("RGBA", (100, 50), (255, 255, 255, 0))
    ImageDraw.Draw(img).rectangle([20, 15, 79, 34], fill=(255, 255, 255, 255))  # white ink, so luminance would fail
    f = tmp_path / "bar.png"
    img.save(f)
    s = images.image_shape(f, center=(1.0, 2.0), size=(0.5, 0.5))
    xmin, ymin, xmax, ymax = s.bbox
    assert xmax - xmin == pytest.approx(0.5) and ymax - ymin == pytest.approx(0.5 / 3)
    assert (xmin + xmax) / 2 == pytest.approx(1.0) and (ymin + ymax) / 2 == pytest.approx(2.0)
    p = shapes.sample_particles(s, DX / 2)
    assert p.n * (DX / 2) ** 2 / PPC == pytest.approx(0.5 * 0.5 / 3, rel=0.03)


def test_orientation_top_of_picture_is_high_y(tmp_path):
    img = Image.new("L", (40, 40), 255)
    ImageDraw.Draw(img).rectangle([0, 0, 39, 9], fill=0)  # a bar along the top rows
    ImageDraw.Draw(img).rectangle([0, 39, 0, 39], fill=0)  # one pixel at the bottom left, to keep the box square
    f = tmp_path / "top.png"
    img.save(f)
    s = images.image_shape(f, center=(0.5, 0.5), size=1.0)
    p = shapes.sample_points(s, 1.0 / 40, ppc=1)
    assert float(p[:, 1].mean()) > 0.8


def test_invert_and_threshold(tmp_path):
    f = tmp_path / "disk.png"
    disk_picture(size=(100, 100), radius=30).save(f)
    m = images.image_mask(f)
    inv = images.image_mask(f, invert=True)
    assert np.array_equal(m, ~inv)
    assert m.sum() == pytest.approx(np.pi * 30 ** 2, rel=0.05)
    grey = tmp_path / "grey.png"
    disk_picture(size=(100, 100), radius=30, ink=100).save(grey)
    assert images.image_mask(grey, threshold=0.5).any()
    with pytest.raises(ValueError, match="empty"):
        images.image_mask(grey, threshold=0.3)


@pytest.mark.parametrize("ext", ["jpg", "gif"])
def test_jpeg_and_gif(tmp_path, ext):
    f = tmp_path / f"disk.{ext}"
    disk_picture(size=(120, 120), mode="RGB", radius=40, ink=(0, 0, 0), paper=(255, 255, 255)).save(f)
    m = images.image_mask(f)
    assert m.sum() == pytest.approx(np.pi * 40 ** 2, rel=0.05)


def test_transparent_gif(tmp_path):
    img = Image.new("P", (60, 60), 0)
    img.putpalette([255, 255, 255, 0, 0, 0] + [0] * 762)
    ImageDraw.Draw(img).rectangle([10, 10, 29, 49], fill=1)
    f = tmp_path / "t.gif"
    img.save(f, transparency=0)
    m = images.image_mask(f)
    assert m.sum() == 20 * 40


def test_mask_from_array():
    a = np.full((10, 10), 255, dtype=np.uint8)
    a[2:5, 3:7] = 0
    m = images.mask_from_image(a)
    assert m.sum() == 12 and m[2:5, 3:7].all()
    with pytest.raises(ValueError, match="uint8"):
        images.mask_from_image(a.astype(np.float32))


def test_not_an_image(tmp_path):
    f = tmp_path / "notes.png"
    f.write_text("this is not a picture")
    with pytest.raises(ValueError, match="notes.png.*not an image"):
        images.image_shape(f)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.png"):
        images.image_shape(tmp_path / "nothing.png")


def test_truncated_image(tmp_path):
    f = tmp_path / "cut.png"
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (200, 200, 3), dtype=np.uint8)).save(f)
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="cut.png.*truncated or corrupt"):
        images.image_mask(f)


def test_empty_mask(tmp_path):
    f = tmp_path / "white.png"
    Image.new("L", (30, 30), 255).save(f)
    with pytest.raises(ValueError, match="white.png.*empty"):
        images.image_shape(f)


def test_full_mask(tmp_path):
    f = tmp_path / "black.png"
    Image.new("L", (30, 30), 0).save(f)
    with pytest.raises(ValueError, match="black.png.*fills the whole"):
        images.image_shape(f)


def test_too_large_by_header(tmp_path):
    f = tmp_path / "huge.png"
    png_header_only(f, 5000, 5000)  # 25 Mpx: under PIL's bomb limit, over ours
    with pytest.raises(ValueError, match="huge.png.*5000x5000.*over the limit"):
        images.image_shape(f)
    g = tmp_path / "small.png"
    disk_picture().save(g)
    with pytest.raises(ValueError, match="over the limit"):
        images.image_shape(g, max_pixels=1000)


def test_decompression_bomb(tmp_path):
    f = tmp_path / "bomb.png"
    png_header_only(f, 100_000, 100_000)  # 1e10 px: PIL itself refuses it
    with pytest.raises(ValueError, match="bomb.png"):
        images.image_shape(f)
