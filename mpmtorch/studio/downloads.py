"""What the Morph tab's download buttons hand out, made from a run's :class:`~mpmtorch.studio.views.Replay`: the frames
the page shows, in the rendering and with the overlay chosen there. A replay exists for a finished run (its
``controls.pt``), a run in progress and a stopped or crashed one (their newest checkpoint), so every download works
for all of them; the CLI's own ``animation.gif`` / ``final.npz`` appear only once a run finishes.

    gif     the animation (pillow, through mpmtorch.pictures.animation.write_gif)
    mp4     the animation (H.264 through mpmtorch.pictures.animation.write_mp4: imageio-ffmpeg or moviepy<2)
    frames  a zip of every frame as PNG, named by frame index and simulation step
    points  a zip of the point clouds in mpmtorch's particle format (load_particles / scene=file reads them):
            initial.npz and final.npz (the replay's last state: x, v, C, F, Jp), and frames.npz (steps, x [T, N, 2],
            F [T, N, 2, 2]) as mpmtorch-simulate writes its frames
"""

from __future__ import annotations

import io
import os
import tempfile
import zipfile

import numpy as np

from ..app.outputs import save_state
from ..pictures import animation
from . import views

KINDS = ("gif", "mp4", "frames", "points")
MEDIA_TYPES = {"gif": "image/gif", "mp4": "video/mp4", "frames": "application/zip", "points": "application/zip"}


def animation_frames(replay: views.Replay, mode: str = "mass", overlay: bool = True) -> list[np.ndarray]:
    return [replay.frame(i, mode, overlay) for i in range(len(replay))]


def _via_file(suffix: str, write) -> bytes:
    """Bytes of a file the library writes to a path (its writers are atomic and path-based)."""
    with tempfile.TemporaryDirectory(prefix="mpmtorch-studio-") as tmp:
        path = os.path.join(tmp, "out" + suffix)
        write(path)
        with open(path, "rb") as f:
            return f.read()


def gif_bytes(replay: views.Replay, mode: str = "mass", overlay: bool = True, fps: float = 10) -> bytes:
    frames = animation_frames(replay, mode, overlay)
    return _via_file(".gif", lambda p: animation.write_gif(p, frames, fps=min(fps, animation.MAX_GIF_FPS)))


def mp4_bytes(replay: views.Replay, mode: str = "mass", overlay: bool = True, fps: float = 10) -> bytes:
    """Raises RuntimeError naming what to install when no MP4 writer is available."""
    if animation.mp4_available() is None:
        raise RuntimeError("MP4 needs imageio-ffmpeg or moviepy<2 on the server (pip install imageio-ffmpeg); "
                           "GIF needs neither")
    frames = animation_frames(replay, mode, overlay)
    return _via_file(".mp4", lambda p: animation.write_mp4(p, frames, fps=fps))


def frames_zip(replay: views.Replay, mode: str = "mass", overlay: bool = True) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:  # PNGs are compressed already
        for i in range(len(replay)):
            z.writestr(f"frame_{i:04d}_step_{replay.steps[i]:05d}.png", views.png_bytes(replay.frame(i, mode, overlay)))
    return buf.getvalue()


def point_clouds_zip(replay: views.Replay) -> bytes:
    particles = replay.scene.particles
    buf = io.BytesIO()
    with tempfile.TemporaryDirectory(prefix="mpmtorch-studio-") as tmp, \
            zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        init = os.path.join(tmp, "initial.npz")
        save_state(init, particles, particles.initial_state())
        z.write(init, "initial.npz")
        if replay.final is not None:
            final = os.path.join(tmp, "final.npz")
            save_state(final, particles, replay.final)
            z.write(final, "final.npz")
        frames = io.BytesIO()
        np.savez(frames, steps=np.array(replay.steps), x=np.stack([x.cpu().numpy() for x in replay.x]),
                 F=np.stack([F.cpu().numpy() for F in replay.F]))
        z.writestr("frames.npz", frames.getvalue())
    return buf.getvalue()


def make(kind: str, replay: views.Replay, run_name: str, mode: str = "mass", overlay: bool = True,
         fps: float = 10) -> tuple[str, bytes]:
    """(file name, bytes) of download ``kind`` (one of KINDS) of a run's replay."""
    if kind not in KINDS:
        raise ValueError(f"download: kind must be one of {KINDS}, got {kind!r}")
    look = f"{mode}{'' if overlay else '_no_target'}"
    if kind == "gif":
        return f"{run_name}_{look}.gif", gif_bytes(replay, mode, overlay, fps)
    if kind == "mp4":
        return f"{run_name}_{look}.mp4", mp4_bytes(replay, mode, overlay, fps)
    if kind == "frames":
        return f"{run_name}_{look}_frames.zip", frames_zip(replay, mode, overlay)
    return f"{run_name}_point_clouds.zip", point_clouds_zip(replay)
