"""Particle sets on disk: our own ``.npz`` format (save/load, bit-exact, no pickle) and PLY / CSV exports.

The ``.npz`` file is a zip of ``.npy`` arrays, written by :func:`save_particles` and read back by
:func:`load_particles` with ``numpy.load(allow_pickle=False)``, so loading a file never runs code. Its keys:

======================  ============================  =====================================================
key                      shape, dtype                  meaning
======================  ============================  =====================================================
``mpmtorch_format``      [] unicode, "particles"       marks the file as ours; any other file is refused
``version``              [] int64, 1                   format version (``FORMAT_VERSION``); newer is refused
``x``, ``v``             [N, 2] float                  positions (world units), velocities (units/s)
``F``, ``C``             [N, 2, 2] float               deformation gradient, APIC affine velocity (1/s)
``mass``, ``vol``        [N] float                     mass, volume (area)
``E``, ``nu``            [N] float                     Young's modulus (Pa), Poisson ratio
``material``             [N] int64                     index into the scene's material list
``Jp``                   [N] float, optional           plastic volume ratio
======================  ============================  =====================================================

All float arrays share one dtype, float32 or float64, and come back in it, bit for bit. ``Particles`` fields that
are None (v, F, C) are written as their defaults (zero, identity, zero). Writes are atomic: the file is written to a
temporary file in the same folder, flushed to disk, then renamed over ``path`` (``os.replace``), so a reader never
sees half a file and a crash leaves the old file intact.

Loading validates everything (marker, version, keys, dtypes, shapes) and turns every failure (not a zip, truncated,
corrupt member, pickled object array, missing key, unknown key, wrong shape) into a ValueError naming the file.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
import zlib
from contextlib import contextmanager
from typing import NamedTuple, Optional, Union

import numpy as np
import torch

from ..physics.particles import Particles

__all__ = ["atomic_writer", "FORMAT_NAME", "FORMAT_VERSION", "LoadedParticles", "save_particles", "load_particles",
           "export_ply", "export_csv"]

FORMAT_KEY = "mpmtorch_format"
FORMAT_NAME = "particles"
VERSION_KEY = "version"
FORMAT_VERSION = 1
D = 2
# name -> trailing shape after N; every one of these is required, Jp is optional.
FLOAT_FIELDS = {"x": (D,), "v": (D,), "F": (D, D), "C": (D, D), "mass": (), "vol": (), "E": (), "nu": ()}
OPTIONAL_FLOAT_FIELDS = {"Jp": ()}
INT_FIELDS = {"material": ()}
FLOAT_DTYPES = (np.float32, np.float64)
# Significant digits that make text round-trip exactly: 9 for float32, 17 for float64.
TEXT_DIGITS = {np.dtype(np.float32): 9, np.dtype(np.float64): 17}

PathLike = Union[str, os.PathLike]
# What numpy and zipfile raise on files that are not well-formed archives of plain arrays.
_READ_ERRORS = (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile, zlib.error, NotImplementedError,
                RuntimeError)


class LoadedParticles(NamedTuple):
    """What :func:`load_particles` returns: the particles and the plastic volume ratio Jp [N] (None if absent)."""

    particles: Particles
    Jp: Optional[torch.Tensor]


@contextmanager
def atomic_writer(path: PathLike, mode: str = "wb"):
    """Context manager: a file object that becomes ``path`` only when the block finishes without error.

    It is a temporary file in ``path``'s folder (created if missing), flushed and fsynced, then renamed over
    ``path`` with ``os.replace``; on error it is removed and ``path`` is untouched. Every writer of the shapes and
    pictures layer (particle files, exports, PNG, GIF) goes through it.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise


def _arrays(particles: Particles, Jp: Optional[torch.Tensor]) -> dict[str, np.ndarray]:
    """The particle fields as numpy arrays (defaults filled in), validated for shape and dtype."""
    op = "save_particles"
    if not isinstance(particles, Particles):
        raise TypeError(f"{op}: particles must be mpmtorch.particles.Particles, got {type(particles).__name__}")
    state = particles.initial_state()  # fills v, F, C defaults
    tensors = {"x": particles.x, "v": state.v, "F": state.F, "C": state.C, "mass": particles.mass,
               "vol": particles.vol, "E": particles.E, "nu": particles.nu, "material": particles.material}
    if Jp is not None:
        tensors["Jp"] = Jp
    dtype = particles.x.dtype
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"{op}: x must be float32 or float64, got {dtype}")
    n = particles.n
    out = {}
    for key, t in tensors.items():
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{op}: {key} must be a torch.Tensor, got {type(t).__name__}")
        trailing = INT_FIELDS.get(key, FLOAT_FIELDS.get(key, OPTIONAL_FLOAT_FIELDS.get(key)))
        if tuple(t.shape) != (n, *trailing):
            raise ValueError(f"{op}: {key} must have shape {[n, *trailing]}, got {list(t.shape)}")
        want = torch.int64 if key in INT_FIELDS else dtype
        if t.dtype != want:
            raise TypeError(f"{op}: {key} must have dtype {want} (like x), got {t.dtype}")
        out[key] = t.detach().cpu().contiguous().numpy()
    return out


def save_particles(path: PathLike, particles: Particles, Jp: Optional[torch.Tensor] = None,
                   compress: bool = False) -> None:
    """Write ``particles`` (and the plastic ratio ``Jp`` [N], if given) to ``path`` atomically.

    The file is written exactly at ``path`` (no ``.npz`` is appended). ``compress=True`` deflates the arrays.
    To save a simulated state, pass ``particles.with_state(state)`` and ``Jp=state.Jp``.
    """
    arrays = _arrays(particles, Jp)
    arrays[FORMAT_KEY] = np.array(FORMAT_NAME)
    arrays[VERSION_KEY] = np.array(FORMAT_VERSION, dtype=np.int64)
    with atomic_writer(path) as f:
        (np.savez_compressed if compress else np.savez)(f, **arrays)


class _FileRefused(ValueError):
    """The ValueError :func:`load_particles` raises; a subclass only so it is not re-wrapped on its way out."""


def _refuse(path: str, why: str) -> ValueError:
    return _FileRefused(f"load_particles: {path!r} is not a readable mpmtorch particle file: {why}")


def load_particles(path: PathLike, device=None) -> LoadedParticles:
    """Read a file written by :func:`save_particles`: ``(particles, Jp)``, bit-exact, never unpickling.

    Raises FileNotFoundError if there is no file and ValueError (naming the file and the problem) if it is not
    ours, of a newer version, truncated or corrupt, or has missing, unknown, misshaped or mistyped arrays.
    """
    name = os.fspath(path)
    if not os.path.isfile(name):
        raise FileNotFoundError(f"load_particles: {name!r} does not exist (or is not a file)")
    arrays: dict[str, np.ndarray] = {}
    try:
        data = np.load(name, allow_pickle=False)
    except _READ_ERRORS as e:
        # With allow_pickle=False numpy refuses a pickle (e.g. random bytes) with a ValueError instead of loading it.
        raise _refuse(name, f"numpy cannot open it as an .npz archive ({type(e).__name__}: {e})") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise _refuse(name, "it is a single .npy array, not an .npz archive")
    try:
        if FORMAT_KEY not in data.files:
            raise _refuse(name, f"it has no {FORMAT_KEY!r} marker (keys: {sorted(data.files)})")
        for key in data.files:
            arrays[key] = data[key]
    except _FileRefused:
        raise
    except _READ_ERRORS as e:
        # "Object arrays cannot be loaded when allow_pickle=False" lands here too: a pickled member is never run.
        raise _refuse(name, f"an array in it is truncated, corrupt or pickled ({type(e).__name__}: {e})") from None
    finally:
        data.close()
    return _validate(name, arrays, device)


def _validate(name: str, arrays: dict[str, np.ndarray], device) -> LoadedParticles:
    marker = arrays[FORMAT_KEY]
    if marker.dtype.kind != "U" or marker.shape != () or str(marker) != FORMAT_NAME:
        raise _refuse(name, f"{FORMAT_KEY} is {marker!r}, expected {FORMAT_NAME!r}")
    if VERSION_KEY not in arrays:
        raise _refuse(name, f"it has no {VERSION_KEY!r} key")
    version = arrays[VERSION_KEY]
    if version.shape != () or version.dtype.kind not in "iu":
        raise _refuse(name, f"{VERSION_KEY} must be an integer scalar, got {version.dtype} {list(version.shape)}")
    if int(version) > FORMAT_VERSION or int(version) < 1:
        raise _refuse(name, f"format version {int(version)} is not supported (this mpmtorch reads versions 1 to "
                            f"{FORMAT_VERSION}; a newer file needs a newer mpmtorch)")
    required = set(FLOAT_FIELDS) | set(INT_FIELDS)
    known = required | set(OPTIONAL_FLOAT_FIELDS) | {FORMAT_KEY, VERSION_KEY}
    missing = sorted(required - set(arrays))
    if missing:
        raise _refuse(name, f"missing arrays {missing}")
    unknown = sorted(set(arrays) - known)
    if unknown:
        raise _refuse(name, f"unknown arrays {unknown} (written by a newer or foreign program?)")
    x = arrays["x"]
    if x.dtype not in FLOAT_DTYPES:
        raise _refuse(name, f"x must be float32 or float64, got {x.dtype}")
    if x.ndim != 2 or x.shape[1] != D:
        raise _refuse(name, f"x must have shape [N, {D}], got {list(x.shape)}")
    n = x.shape[0]
    fields = {**FLOAT_FIELDS, **OPTIONAL_FLOAT_FIELDS, **INT_FIELDS}
    tensors = {}
    for key, trailing in fields.items():
        if key not in arrays:
            continue
        a = arrays[key]
        want = np.dtype(np.int64) if key in INT_FIELDS else x.dtype
        if a.dtype != want:
            raise _refuse(name, f"{key} must have dtype {want} (like x), got {a.dtype}")
        if a.shape != (n, *trailing):
            raise _refuse(name, f"{key} must have shape {[n, *trailing]}, got {list(a.shape)}")
        t = torch.from_numpy(np.array(a, copy=True))
        tensors[key] = t if device is None else t.to(device)
    Jp = tensors.pop("Jp", None)
    return LoadedParticles(Particles(**tensors), Jp)


def _table(particles: Particles, Jp: Optional[torch.Tensor]) -> tuple[list[str], np.ndarray, np.dtype]:
    a = _arrays(particles, Jp)
    n = particles.n
    cols = {"x": a["x"][:, 0], "y": a["x"][:, 1], "vx": a["v"][:, 0], "vy": a["v"][:, 1],
            "F00": a["F"][:, 0, 0], "F01": a["F"][:, 0, 1], "F10": a["F"][:, 1, 0], "F11": a["F"][:, 1, 1],
            "C00": a["C"][:, 0, 0], "C01": a["C"][:, 0, 1], "C10": a["C"][:, 1, 0], "C11": a["C"][:, 1, 1],
            "mass": a["mass"], "vol": a["vol"], "E": a["E"], "nu": a["nu"]}
    if "Jp" in a:
        cols["Jp"] = a["Jp"]
    table = np.stack(list(cols.values()), axis=1) if n else np.zeros((0, len(cols)), a["x"].dtype)
    return list(cols), table, a["x"].dtype


def export_csv(path: PathLike, particles: Particles, Jp: Optional[torch.Tensor] = None) -> None:
    """Write one CSV row per particle (header ``x,y,vx,vy,F00,...,C11,mass,vol,E,nu[,Jp],material``), atomically.

    Floats are written with enough digits to read back exactly (9 for float32, 17 for float64).
    """
    names, table, dtype = _table(particles, Jp)
    material = particles.material.detach().cpu().numpy()
    digits = TEXT_DIGITS[np.dtype(dtype)]
    with atomic_writer(path, "w") as f:
        f.write(",".join(names + ["material"]) + "\n")
        for row, m in zip(table, material):
            f.write(",".join(f"{v:.{digits}g}" for v in row) + f",{int(m)}\n")


def export_ply(path: PathLike, particles: Particles) -> None:
    """Write an ASCII PLY point cloud (vertex properties ``x y z mass``, z = 0) for viewers such as MeshLab.

    The property type is ``float`` for float32 particles and ``double`` for float64, written exactly.
    """
    a = _arrays(particles, None)
    x, mass = a["x"], a["mass"]
    kind = "float" if x.dtype == np.float32 else "double"
    digits = TEXT_DIGITS[x.dtype]
    with atomic_writer(path, "w") as f:
        f.write("ply\nformat ascii 1.0\ncomment written by mpmtorch\n")
        f.write(f"element vertex {x.shape[0]}\n")
        for prop in ("x", "y", "z", "mass"):
            f.write(f"property {kind} {prop}\n")
        f.write("end_header\n")
        for (px, py), m in zip(x, mass):
            f.write(f"{px:.{digits}g} {py:.{digits}g} 0 {m:.{digits}g}\n")
