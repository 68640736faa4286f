"""Uploaded pictures: checked before anything reads them as a shape, stored under a name the studio makes.

A file is refused (ValueError with a message for the page) when it is empty, larger than ``MAX_UPLOAD_BYTES``, not an
image pillow decodes, smaller than ``MIN_SIDE`` pixels on a side, or when its mask is empty or full. The browser's
file name is never used as a path: the stored file is ``<sha256 of the bytes>.png`` (re-encoded), and the name is
only echoed back, with anything unprintable replaced.
"""

from __future__ import annotations

import hashlib
import io
import os
import tempfile

import numpy as np

from ..shapes.images import mask_from_image, read_image

MAX_UPLOAD_BYTES = 10 * 1024 * 1024
MIN_SIDE = 8
MAX_NAME_CHARS = 80


def display_name(name) -> str:
    """A browser-supplied file name made safe to show: str or bytes, any encoding, trimmed."""
    if isinstance(name, bytes):
        name = name.decode("utf-8", "replace")
    name = str(name).encode("utf-8", "replace").decode("utf-8")
    name = "".join(c if c.isprintable() else "?" for c in name)
    return (name[:MAX_NAME_CHARS] + "...") if len(name) > MAX_NAME_CHARS else (name or "(no name)")


def accept_upload(name, data: bytes, uploads: str) -> str:
    """Check an uploaded picture and store it in ``uploads``; returns the stored path. Raises ValueError."""
    shown = display_name(name)
    if not data:
        raise ValueError(f"{shown}: the file is empty")
    if len(data) > MAX_UPLOAD_BYTES:
        raise ValueError(f"{shown}: {len(data) / 2**20:.1f} MB is over the {MAX_UPLOAD_BYTES // 2**20} MB limit")
    os.makedirs(uploads, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".upload-", dir=uploads)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        try:
            img = read_image(tmp)
        except (ValueError, FileNotFoundError) as exc:
            raise ValueError(f"{shown}: {str(exc).replace(repr(tmp), 'the file')}") from None
    finally:
        os.unlink(tmp)
    if min(img.size) < MIN_SIDE:
        raise ValueError(f"{shown}: {img.size[0]}x{img.size[1]} pixels is too small for a shape (at least "
                         f"{MIN_SIDE}x{MIN_SIDE})")
    try:
        mask_from_image(np.asarray(img), name=shown)
    except ValueError as exc:
        raise ValueError(str(exc)) from None
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    png = buf.getvalue()
    path = os.path.join(uploads, hashlib.sha256(png).hexdigest()[:32] + ".png")
    with open(path, "wb") as f:
        f.write(png)
    return path
