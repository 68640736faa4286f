"""Animations from a list of frames: GIF (pillow), MP4 (imageio-ffmpeg or moviepy<2, optional) and the uint8
tensor [1, T, 3, H, W] that TensorBoard's ``SummaryWriter.add_video`` takes.

A frame is anything :func:`mpmtorch.render.as_rgb_array` accepts: a PIL image, or an array / tensor [H, W],
[H, W, 3] or [H, W, 4] (uint8, or float in [0, 1]). Every frame is resized to ``size = (width, height)`` in pixels,
by default the first frame's size. Note that TensorBoard's own video writer also needs ``moviepy<2``.
"""

from __future__ import annotations

import os
import tempfile
from typing import Optional, Sequence, Union

import numpy as np
import torch

from ..shapes.pointcloud_io import atomic_writer, creation_mode
from .render import as_rgb_array

__all__ = ["frames_to_arrays", "write_gif", "write_mp4", "video_tensor", "mp4_available"]

# GIF frame durations are stored in hundredths of a second, so fps above 50 cannot be honoured by most viewers.
MAX_GIF_FPS = 50
MP4_CODEC = "libx264"
MP4_PIXEL_FORMAT = "yuv420p"  # the one every player decodes; it needs even width and height

PathLike = Union[str, os.PathLike]


def frames_to_arrays(frames: Sequence, size: Optional[Sequence[int]] = None) -> list[np.ndarray]:
    """Frames as uint8 arrays [H, W, 3] of one size (``size = (width, height)``, default the first frame's)."""
    from PIL import Image

    if len(frames) == 0:
        raise ValueError("animation: needs at least one frame")
    arrays = [as_rgb_array(f) for f in frames]
    if size is None:
        W, H = arrays[0].shape[1], arrays[0].shape[0]
    else:
        W, H = (int(s) for s in size)
        if W < 1 or H < 1:
            raise ValueError(f"animation: size must be (width, height) in positive pixels, got {size!r}")
    out = []
    for a in arrays:
        if a.shape[:2] != (H, W):
            a = np.asarray(Image.fromarray(a).resize((W, H), Image.BILINEAR))
        out.append(a)
    return out


def _check_fps(fps) -> float:
    if not isinstance(fps, (int, float)) or not fps > 0:
        raise ValueError(f"animation: fps must be a positive number, got {fps!r}")
    return float(fps)


def write_gif(path: PathLike, frames: Sequence, fps: float = 10, size: Optional[Sequence[int]] = None,
              loop: int = 0) -> None:
    """Write an animated GIF at ``path`` (atomically). ``loop=0`` repeats forever; fps at most ``MAX_GIF_FPS``.

    GIF stores frame durations in hundredths of a second, so ``1 / fps`` is rounded to 10 ms (8 fps plays at 8.3).
    """
    from PIL import Image

    fps = _check_fps(fps)
    if fps > MAX_GIF_FPS:
        raise ValueError(f"write_gif: GIF timing is in 1/100 s, so fps must be at most {MAX_GIF_FPS}, got {fps}; "
                         f"drop frames instead")
    pics = [Image.fromarray(a) for a in frames_to_arrays(frames, size)]
    duration = int(round(1000.0 / fps))  # ms per frame
    with atomic_writer(path) as f:
        pics[0].save(f, format="GIF", save_all=True, append_images=pics[1:], duration=duration, loop=int(loop),
                     disposal=1)


def mp4_available() -> Optional[str]:
    """Which tool will write MP4: ``"imageio-ffmpeg"``, ``"moviepy"``, or None if neither is installed."""
    try:
        import imageio_ffmpeg

        imageio_ffmpeg.get_ffmpeg_exe()
        return "imageio-ffmpeg"
    except (ImportError, RuntimeError):
        pass
    try:
        from moviepy.editor import ImageSequenceClip  # noqa: F401

        return "moviepy"
    except Exception:  # moviepy raises a variety of errors when its ffmpeg is missing
        return None


def write_mp4(path: PathLike, frames: Sequence, fps: float = 30, size: Optional[Sequence[int]] = None) -> None:
    """Write an H.264 MP4 at ``path`` (atomically) with imageio-ffmpeg, or moviepy<2 if that is what is installed.

    Odd widths or heights are padded by one white pixel (yuv420p needs even sizes). Raises RuntimeError naming the
    packages to install when neither is available.
    """
    fps = _check_fps(fps)
    arrays = frames_to_arrays(frames, size)
    H, W = arrays[0].shape[:2]
    if H % 2 or W % 2:
        arrays = [np.pad(a, ((0, H % 2), (0, W % 2), (0, 0)), constant_values=255) for a in arrays]
        H, W = H + H % 2, W + W % 2
    tool = mp4_available()
    if tool is None:
        raise RuntimeError("write_mp4: MP4 needs imageio-ffmpeg or moviepy<2 (pip install imageio-ffmpeg, or "
                           "pip install 'moviepy<2'); write_gif needs neither")
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".mp4", dir=folder)
    os.fchmod(fd, creation_mode())  # mkstemp makes 0o600: follow the umask like the run's other files
    os.close(fd)
    try:
        if tool == "imageio-ffmpeg":
            import imageio_ffmpeg

            writer = imageio_ffmpeg.write_frames(tmp, (W, H), fps=fps, codec=MP4_CODEC, pix_fmt_out=MP4_PIXEL_FORMAT,
                                                 macro_block_size=1, ffmpeg_log_level="error")
            writer.send(None)
            for a in arrays:
                writer.send(np.ascontiguousarray(a))
            writer.close()
        else:
            from moviepy.editor import ImageSequenceClip

            ImageSequenceClip(arrays, fps=fps).write_videofile(tmp, codec=MP4_CODEC, audio=False, logger=None)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def video_tensor(frames: Sequence, size: Optional[Sequence[int]] = None) -> torch.Tensor:
    """Frames as a uint8 tensor [1, T, 3, H, W] for ``SummaryWriter.add_video(tag, video, fps=...)``."""
    arrays = frames_to_arrays(frames, size)
    return torch.from_numpy(np.stack(arrays)).permute(0, 3, 1, 2).unsqueeze(0).contiguous()
