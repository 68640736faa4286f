"""Images as shapes: a picture file (PNG, JPEG, GIF, anything pillow reads) -> boolean mask -> :class:`MaskShape`.

The mask is taken from the alpha channel when the image has one that is not constant (opaque means inside), and
otherwise from luminance (dark means inside: a black drawing on white paper). ``invert=True`` swaps inside and
outside. ``threshold`` is a fraction of full scale in [0, 1]: inside is ``alpha >= threshold`` or
``luminance < threshold``. An animated GIF contributes its first frame.

The shape is placed by the box it is fit into: ``center`` (world units) and ``size`` (a number for a square box, or
``(width, height)``); the mask's aspect ratio is kept, and empty borders are cropped first, so the drawing itself
fills the box along its longer side. Then :func:`mpmtorch.shapes.sample_particles` fills it like any shape.

Masks follow the picture convention of :mod:`mpmtorch.shapes`: bool [H, W], row 0 the top of the picture.

Every failure names the file: not an image or unreadable (truncated, corrupt), larger than ``max_pixels`` (default
``MAX_IMAGE_PIXELS``) or than PIL's own decompression-bomb limit, an empty mask, or a mask that fills the whole
picture (almost always a wrong threshold or a missing ``invert``).
"""

from __future__ import annotations

import os
import warnings
from typing import Sequence, Union

import numpy as np

from .primitives import MaskShape, Size

__all__ = ["MAX_IMAGE_PIXELS", "MAX_IMAGE_SIDE", "read_image", "image_mask", "mask_from_image", "image_shape",
           "image_colors"]

# Images above 4096 x 4096 pixels are refused: a target shape never needs them, and a crafted file may be a bomb.
MAX_IMAGE_SIDE = 4096
MAX_IMAGE_PIXELS = MAX_IMAGE_SIDE * MAX_IMAGE_SIDE
MASK_MODES = ("auto", "alpha", "luminance")
# Alpha is "not constant" when it spans more than this many levels of 255; a uniformly opaque image has none.
ALPHA_CONSTANT_TOLERANCE = 0


def read_image(path: Union[str, os.PathLike], max_pixels: int = MAX_IMAGE_PIXELS, max_side: int = MAX_IMAGE_SIDE):
    """Open and fully decode the image at ``path`` (first frame) into an RGBA ``PIL.Image``.

    The size is checked from the header, before any pixel is decoded: more than ``max_pixels`` pixels or a side
    longer than ``max_side`` is refused, and PIL's decompression-bomb error and warning are turned into the same
    ValueError. Raises FileNotFoundError if there is no such file, ValueError for everything else.
    """
    from PIL import Image, UnidentifiedImageError

    name = os.fspath(path)
    if not os.path.isfile(name):
        raise FileNotFoundError(f"image file {name!r} does not exist (or is not a file)")
    max_pixels, max_side = int(max_pixels), int(max_side)
    if max_pixels < 1 or max_side < 1:
        raise ValueError(f"max_pixels and max_side must be positive integers, got {max_pixels} and {max_side}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(name) as img:
                W, H = img.size
                too_large = W * H > max_pixels or max(W, H) > max_side
                if not too_large:
                    img.seek(0)
                    img.load()
                    rgba = img.convert("RGBA")
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as e:
        raise ValueError(f"image file {name!r} is refused as a possible decompression bomb ({e}); "
                         f"downscale it to at most {max_side}x{max_side} pixels") from None
    except UnidentifiedImageError:
        raise ValueError(f"file {name!r} is not an image pillow can read (PNG, JPEG, GIF, ...)") from None
    except (OSError, SyntaxError, EOFError, ValueError) as e:
        raise ValueError(f"image file {name!r} could not be decoded, it may be truncated or corrupt: {e}") from None
    if too_large:
        raise ValueError(f"image file {name!r} is {W}x{H} pixels, over the limit of {max_pixels:,} pixels and "
                         f"{max_side} per side; downscale it first (or raise max_pixels / max_side)")
    return rgba


def mask_from_image(image, threshold: float = 0.5, invert: bool = False, mode: str = "auto",
                    name: str = "image") -> np.ndarray:
    """Boolean mask [H, W] (row 0 = top) of a ``PIL.Image`` or a uint8 array [H, W], [H, W, 3] or [H, W, 4].

    ``mode``: "alpha" (inside = alpha >= threshold), "luminance" (inside = luminance < threshold, ITU-R 601 luma),
    or "auto": alpha if the image has a non-constant alpha channel, else luminance. ``threshold`` in [0, 1] of full
    scale. Raises ValueError (naming ``name``) if the mask is empty or fills the whole picture.
    """
    from PIL import Image

    if mode not in MASK_MODES:
        raise ValueError(f"{name}: mode must be one of {MASK_MODES}, got {mode!r}")
    if not isinstance(threshold, (int, float)) or not 0.0 <= threshold <= 1.0:
        raise ValueError(f"{name}: threshold must be in [0, 1] (a fraction of full scale), got {threshold!r}")
    if isinstance(image, Image.Image):
        has_alpha = image.mode in ("RGBA", "LA", "PA") or "transparency" in image.info
        a = np.asarray(image.convert("RGBA"))
    else:
        a = np.asarray(image)
        if a.dtype != np.uint8:
            raise ValueError(f"{name}: an image array must be uint8, got {a.dtype}")
        if a.ndim == 2:
            a = np.stack([a, a, a, np.full_like(a, 255)], axis=-1)
        if a.ndim != 3 or a.shape[2] not in (3, 4):
            raise ValueError(f"{name}: an image array must be [H, W], [H, W, 3] or [H, W, 4], got {list(a.shape)}")
        has_alpha = a.shape[2] == 4
        if a.shape[2] == 3:
            a = np.concatenate([a, np.full_like(a[..., :1], 255)], axis=-1)
    alpha = a[..., 3]
    use_alpha = mode == "alpha" or (
        mode == "auto" and has_alpha and int(alpha.max()) - int(alpha.min()) > ALPHA_CONSTANT_TOLERANCE)
    level = threshold * 255.0
    if use_alpha:
        mask = alpha.astype(np.float64) >= level
        rule = f"alpha >= {threshold}"
    else:
        rgb = a[..., :3].astype(np.float64)
        luma = 0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]
        mask = luma < level
        rule = f"luminance < {threshold}"
    if invert:
        mask = ~mask
        rule = f"not ({rule})"
    if not mask.any():
        raise ValueError(f"{name}: the mask ({rule}) is empty: no pixel is inside; change threshold or set "
                         f"invert={not invert}")
    if mask.all():
        raise ValueError(f"{name}: the mask ({rule}) fills the whole {mask.shape[1]}x{mask.shape[0]} picture, so it "
                         f"has no outline; change threshold or set invert={not invert}")
    return mask


def image_mask(path: Union[str, os.PathLike], threshold: float = 0.5, invert: bool = False, mode: str = "auto",
               max_pixels: int = MAX_IMAGE_PIXELS, max_side: int = MAX_IMAGE_SIDE) -> np.ndarray:
    """Boolean mask [H, W] (row 0 = top) of the image file at ``path``; see :func:`mask_from_image`."""
    img = read_image(path, max_pixels, max_side)
    # read_image converted to RGBA; a file without real transparency has alpha 255 everywhere, which "auto" skips.
    return mask_from_image(np.asarray(img), threshold, invert, mode, name=f"image file {os.fspath(path)!r}")


def image_shape(path: Union[str, os.PathLike], center: Sequence[float] = (0.5, 0.5), size: Size = 0.5,
                threshold: float = 0.5, invert: bool = False, mode: str = "auto", crop: bool = True,
                max_pixels: int = MAX_IMAGE_PIXELS, max_side: int = MAX_IMAGE_SIDE) -> MaskShape:
    """The image file at ``path`` as a shape fit into the world box (``center``, ``size``), aspect kept.

    See the module docstring for how the mask is chosen and for the errors.
    """
    mask = image_mask(path, threshold, invert, mode, max_pixels, max_side)
    return MaskShape(mask, center, size, crop=crop, name=f"image({os.path.basename(os.fspath(path))})")




def image_colors(path: Union[str, os.PathLike], x, center: Sequence[float] = (0.5, 0.5), size: Size = 0.5,
                 threshold: float = 0.5, invert: bool = False, mode: str = "auto", crop: bool = True,
                 max_pixels: int = MAX_IMAGE_PIXELS, max_side: int = MAX_IMAGE_SIDE):
    """RGB colours [N, 3] in [0, 1] (float64 tensor) of the picture at ``path`` at world points x [N, 2], the
    picture placed exactly as :func:`image_shape` with the same arguments places its mask (so particles sampled from
    that shape take the colour of the pixel they sit on: report §6.5, particles that carry paint). Points outside
    the picture are white. Transparent pixels are composited over white. Raises ValueError (naming the file) if the
    picture is all white: it holds no paint."""
    import torch

    from .primitives import _as_points

    name = os.fspath(path)
    img = np.asarray(read_image(path, max_pixels, max_side)).astype(np.float64) / 255.0  # [H, W, 4]
    rgb = img[..., :3] * img[..., 3:] + (1.0 - img[..., 3:])  # over white paper
    if float(rgb.min()) >= 1.0:
        raise ValueError(f"image file {name!r} is all white: it holds no paint to colour particles with")
    mask = mask_from_image((img * 255.0 + 0.5).astype(np.uint8), threshold, invert, mode, name=f"image file {name!r}")
    if crop:
        rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
        rgb = rgb[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
        mask = mask[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    shape = MaskShape(mask, center, size, crop=False)
    p = _as_points(x, "image_colors")
    (cx, cy), (hx, hy) = shape.center, shape.half_size
    H, W = mask.shape
    col = torch.floor(((p[:, 0] - cx) / hx + 1.0) * (W / 2.0))
    row = (H - 1) - torch.floor(((p[:, 1] - cy) / hy + 1.0) * (H / 2.0))
    ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    flat = (row.clamp(0, H - 1) * W + col.clamp(0, W - 1)).to(torch.int64)
    table = torch.from_numpy(np.ascontiguousarray(rgb.reshape(-1, 3)))
    out = table[flat]
    out[~ok] = 1.0
    return out
