"""Writes the small pictures of the README's "Beyond F" experiments into mpmtorch/data/ (run once; they are committed).

painting_a.png / painting_b.png: two 64x64 paintings on a transparent ground (report §6.5: the paint of one moves to
form the other). heavy_disk.png: a grey disk with two black blobs on white (report §6.6: dark = heavy)."""

import os

from PIL import Image, ImageDraw

OUT = os.path.join(os.path.dirname(__file__), "..", "mpmtorch", "data")
RED, GREEN, BLUE = (220, 40, 40, 255), (30, 160, 60, 255), (40, 70, 220, 255)


def painting_a() -> Image.Image:
    """A disk painted in three horizontal bands: red over green over blue."""
    img = Image.new("RGBA", (64, 64), (255, 255, 255, 0))
    band = Image.new("RGBA", (64, 64), (0, 0, 0, 0))
    d = ImageDraw.Draw(band)
    d.rectangle([0, 0, 63, 21], fill=RED)
    d.rectangle([0, 22, 63, 42], fill=GREEN)
    d.rectangle([0, 43, 63, 63], fill=BLUE)
    mask = Image.new("L", (64, 64), 0)
    ImageDraw.Draw(mask).ellipse([4, 4, 59, 59], fill=255)
    img.paste(band, (0, 0), mask)
    return img


def painting_b() -> Image.Image:
    """The same paint as three vertical stripes in another order: blue | red | green, in a square."""
    img = Image.new("RGBA", (64, 64), (255, 255, 255, 0))
    d = ImageDraw.Draw(img)
    d.rectangle([8, 8, 23, 55], fill=BLUE)
    d.rectangle([24, 8, 39, 55], fill=RED)
    d.rectangle([40, 8, 55, 55], fill=GREEN)
    return img


def heavy_disk() -> Image.Image:
    img = Image.new("RGB", (64, 64), (255, 255, 255))
    d = ImageDraw.Draw(img)
    d.ellipse([4, 4, 59, 59], fill=(120, 120, 120))
    d.ellipse([12, 22, 28, 38], fill=(0, 0, 0))
    d.ellipse([36, 22, 52, 38], fill=(0, 0, 0))
    return img


if __name__ == "__main__":
    for name, make in (("painting_a", painting_a), ("painting_b", painting_b), ("heavy_disk", heavy_disk)):
        make().save(os.path.join(OUT, f"{name}.png"))
