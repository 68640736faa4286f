"""Particle sets on disk: our own ``.npz`` format (save/load, bit-exact, no pickle) and PLY / CSV exports.

The ``.npz`` file is a zip of ``.npy`` arrays, written by :func:`save_particles` and read back by
:func:`load_particles` with ``numpy.load(allow_pickle=False)``, so loading a file never runs code. Its keys:

======================  ============================  =====================================================
key                      shape, dtype                  meaning
======================  ============================  =====================================================
``mpmtorch_format``      [] unicode, "particles"       marks the file as ours; any other file is refused
``version``              [] int64, 1                   format version (``FORMAT_VERSION``); newer is refused
``x``, ``v``             [N, D] float                  positions (world units), velocities (units/s)
``F``, ``C``             [N, D, D] float               deformation gradient, APIC affine velocity (1/s)
``mass``, ``vol``        [N] float                     mass, volume (area in 2D)
``E``, ``nu``            [N] float                     Young's modulus (Pa), Poisson ratio
``material``             [N] int64                     index into the scene's material list
``Jp``                   [N] float, optional           plastic volume ratio
======================  ============================  =====================================================

D is 2 or 3, the same for every array of a file (read from ``x``, or from ``F`` where ``x`` is misshapen). All
float arrays share one dtype, float32 or float64, and come back in it, bit for bit. ``Particles`` fields that
are None (v, F, C) are written as their defaults (zero, identity, zero). Writes are atomic: the file is written to a
temporary file in the same folder, flushed to disk, then renamed over ``path`` (``os.replace``), so a reader never
sees half a file and a crash leaves the old file intact.

Text round trips: :func:`export_csv` / :func:`import_csv` and :func:`export_ply` / :func:`read_ply` write enough
digits (9 for float32, 17 for float64) that reading back gives the same bits. :func:`load_point_cloud` reads
positions [N, D] from any of these files (npz, PLY ascii or binary, CSV, whitespace ``.xyz`` text, ``.npy``): the
point clouds that become target shapes or bodies.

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

from ..control.checkpoint import creation_mode
from ..physics.particles import Particles

__all__ = ["atomic_writer", "creation_mode", "check_body", "FORMAT_NAME", "FORMAT_VERSION", "LoadedParticles", "save_particles", "load_particles",
           "export_ply", "export_csv", "import_csv", "read_ply", "load_point_cloud", "float_fields"]

FORMAT_KEY = "mpmtorch_format"
FORMAT_NAME = "particles"
VERSION_KEY = "version"
FORMAT_VERSION = 1
D = 2
DIMENSIONS = (2, 3)


def float_fields(dim: int) -> dict[str, tuple]:
    """name -> trailing shape after N of the required float arrays of a ``dim``-dimensional particle set."""
    return {"x": (dim,), "v": (dim,), "F": (dim, dim), "C": (dim, dim), "mass": (), "vol": (), "E": (), "nu": ()}


# name -> trailing shape after N (2D); every one of these is required, Jp is optional.
FLOAT_FIELDS = float_fields(D)
OPTIONAL_FLOAT_FIELDS = {"Jp": ()}
INT_FIELDS = {"material": ()}
FLOAT_DTYPES = (np.float32, np.float64)
# Significant digits that make text round-trip exactly: 9 for float32, 17 for float64.
TEXT_DIGITS = {np.dtype(np.float32): 9, np.dtype(np.float64): 17}

PathLike = Union[str, os.PathLike]
# What numpy and zipfile raise on files that are not well-formed archives of plain arrays.
_READ_ERRORS = (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile, zlib.error, NotImplementedError,
                RuntimeError, MemoryError)


AXES = ("x", "y", "z")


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
        os.fchmod(fd, creation_mode())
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
    if particles.x.dim() != 2 or particles.x.shape[1] not in DIMENSIONS:
        raise ValueError(f"{op}: x must have shape [N, 2] or [N, 3], got {list(particles.x.shape)}")
    floats = float_fields(particles.x.shape[1])
    out = {}
    for key, t in tensors.items():
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{op}: {key} must be a torch.Tensor, got {type(t).__name__}")
        trailing = INT_FIELDS.get(key, floats.get(key, OPTIONAL_FLOAT_FIELDS.get(key)))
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


def _check_members(name: str) -> None:
    """Read each member's .npy header (not its data) and refuse one whose header claims more data than the member
    holds (e.g. 1e12 rows: numpy would try to allocate them) or an object (pickled) array."""
    try:
        with zipfile.ZipFile(name) as z:
            for info in z.infolist():
                key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                with z.open(info) as f:
                    version = np.lib.format.read_magic(f)
                    header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                              else np.lib.format.read_array_header_2_0)
                    shape, _, dtype = header(f)
                    data_bytes = info.file_size - f.tell()
                if dtype.hasobject:
                    raise _refuse(name, f"array {key!r} is an object (pickled) array; such files are never loaded")
                claimed = int(np.prod(shape, dtype=object)) * dtype.itemsize
                if claimed != data_bytes:
                    raise _refuse(name, f"array {key!r}: its header claims shape {list(shape)} of {dtype} "
                                        f"({claimed:.3g} bytes) but the file holds {data_bytes} bytes of it")
    except _FileRefused:
        raise
    except _READ_ERRORS:
        return  # not a zip, or a member numpy cannot parse: np.load below names the problem


def check_body(particles: Particles, source: str) -> None:
    """Refuse a particle set that cannot be simulated: no particles, non-finite values, non-positive masses or
    volumes. ``source`` names the file it came from (the message names it and the field)."""
    if particles.n == 0:
        raise ValueError(f"{source!r}: field 'x' holds no particles (N = 0); a body needs at least one")
    for key in ("x", "v", "F", "C", "mass", "vol", "E", "nu"):
        t = getattr(particles, key)
        if t is None:
            continue
        bad = ~torch.isfinite(t.reshape(t.shape[0], -1)).all(dim=1)
        if bool(bad.any()):
            p = int(torch.nonzero(bad)[0])
            raise ValueError(f"{source!r}: field {key!r} holds non-finite values ({int(bad.sum())} particles, first "
                             f"particle {p}: {t[p].flatten().tolist()})")
    for key in ("mass", "vol"):
        t = getattr(particles, key)
        if not bool((t > 0).all()):
            p = int(torch.nonzero(~(t > 0))[0])
            raise ValueError(f"{source!r}: field {key!r} must be positive, particle {p} has {float(t[p]):.3g}")


def load_particles(path: PathLike, device=None) -> LoadedParticles:
    """Read a file written by :func:`save_particles`: ``(particles, Jp)``, bit-exact, never unpickling.

    Raises FileNotFoundError if there is no file and ValueError (naming the file and the problem) if it is not
    ours, of a newer version, truncated or corrupt, or has missing, unknown, misshaped or mistyped arrays.
    """
    name = os.fspath(path)
    if not os.path.isfile(name):
        raise FileNotFoundError(f"load_particles: {name!r} does not exist (or is not a file)")
    arrays: dict[str, np.ndarray] = {}
    _check_members(name)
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
    # The dimension is x's; where x is misshapen, F's (so the message names the array that is wrong).
    F = arrays["F"]
    dim_x = x.shape[1] if x.ndim == 2 else None
    dim_F = F.shape[1] if F.ndim == 3 and F.shape[1] == F.shape[2] else None
    dim = dim_x if dim_x in DIMENSIONS and dim_F in (None, dim_x) else dim_F
    if dim not in DIMENSIONS:
        raise _refuse(name, f"x must have shape [N, 2] or [N, 3], got {list(x.shape)}")
    if x.ndim != 2 or x.shape[1] != dim:
        raise _refuse(name, f"x must have shape [N, {dim}] (like F), got {list(x.shape)}")
    n = x.shape[0]
    fields = {**float_fields(dim), **OPTIONAL_FLOAT_FIELDS, **INT_FIELDS}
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
    dim = a["x"].shape[1]
    axes = AXES[:dim]
    cols = {ax: a["x"][:, i] for i, ax in enumerate(axes)}
    cols.update({"v" + ax: a["v"][:, i] for i, ax in enumerate(axes)})
    for key in ("F", "C"):
        cols.update({f"{key}{i}{j}": a[key][:, i, j] for i in range(dim) for j in range(dim)})
    cols.update({"mass": a["mass"], "vol": a["vol"], "E": a["E"], "nu": a["nu"]})
    if "Jp" in a:
        cols["Jp"] = a["Jp"]
    table = np.stack(list(cols.values()), axis=1) if n else np.zeros((0, len(cols)), a["x"].dtype)
    return list(cols), table, a["x"].dtype


def export_csv(path: PathLike, particles: Particles, Jp: Optional[torch.Tensor] = None) -> None:
    """Write one CSV row per particle (header ``x,y[,z],vx,vy[,vz],F00,...,C11|C22,mass,vol,E,nu[,Jp],material``),
    atomically; :func:`import_csv` reads it back.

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
    """Write an ASCII PLY point cloud (vertex properties ``x y z mass``; z = 0 for 2D particles) for viewers such as
    MeshLab; :func:`read_ply` reads it back.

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
        for p, m in zip(x, mass):
            z = f"{p[2]:.{digits}g}" if x.shape[1] == 3 else "0"
            f.write(f"{p[0]:.{digits}g} {p[1]:.{digits}g} {z} {m:.{digits}g}\n")


# --------------------------------------------------------------------------------------------------- readers

# PLY property types -> numpy dtypes (both the names of the PLY spec and their sized aliases).
PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
             "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
             "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _text_error(op: str, path: str, why: str) -> ValueError:
    return ValueError(f"{op}: {path!r} is not a readable file of this kind: {why}")


def read_ply(path: PathLike) -> dict[str, np.ndarray]:
    """The vertex properties of a PLY file (ascii, binary_little_endian or binary_big_endian) as name -> [N] arrays
    in the file's types (``float`` -> float32, ``double`` -> float64, so our exports read back bit for bit).

    Other elements (faces, ...) are skipped where they follow the vertices; list properties on vertices are refused.
    Raises FileNotFoundError, or ValueError naming the file for anything that is not a well-formed PLY.
    """
    op = "read_ply"
    name = os.fspath(path)
    if not os.path.isfile(name):
        raise FileNotFoundError(f"{op}: {name!r} does not exist (or is not a file)")
    with open(name, "rb") as f:
        raw = f.read()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise _text_error(op, name, "no 'ply' magic line or no 'end_header'")
    try:
        header = raw[:end].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise _text_error(op, name, "the header is not ASCII text") from None
    body_start = raw.index(b"\n", end) + 1 if b"\n" in raw[end:] else len(raw)
    fmt, elements = None, []
    for line in header[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) >= 2:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3:
            try:
                elements.append((words[1], int(words[2]), []))
            except ValueError:
                raise _text_error(op, name, f"bad element line {line!r}") from None
        elif words[0] == "property" and elements:
            if words[1] == "list":
                elements[-1][2].append((words[-1], None))
            elif len(words) == 3 and words[1] in PLY_TYPES:
                elements[-1][2].append((words[2], PLY_TYPES[words[1]]))
            else:
                raise _text_error(op, name, f"bad property line {line!r}")
        else:
            raise _text_error(op, name, f"unexpected header line {line!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise _text_error(op, name, f"unknown format {fmt!r}")
    vertex = next((e for e in elements if e[0] == "vertex"), None)
    if vertex is None:
        raise _text_error(op, name, "it has no 'element vertex'")
    before = elements[:elements.index(vertex)]
    if before:
        raise _text_error(op, name, "elements before 'vertex' are not supported")
    _, n, props = vertex
    if any(t is None for _, t in props):
        raise _text_error(op, name, "list properties on vertices are not supported")
    if fmt == "ascii":
        lines = raw[body_start:].decode("ascii", errors="replace").splitlines()
        if len(lines) < n:
            raise _text_error(op, name, f"{n} vertices declared, {len(lines)} lines found")
        rows = [line.split() for line in lines[:n]]
        if any(len(r) != len(props) for r in rows):
            raise _text_error(op, name, f"a vertex line does not have {len(props)} values")
        try:
            # Decimal text -> float64 -> the property type: exact for text written with 9 (float) or 17 digits.
            return {p: np.array([float(r[k]) for r in rows], dtype=np.float64).astype(t)
                    for k, (p, t) in enumerate(props)}
        except ValueError as e:
            raise _text_error(op, name, f"a vertex value is not a number ({e})") from None
    order = "<" if fmt == "binary_little_endian" else ">"
    dtype = np.dtype([(p, order + t) for p, t in props])
    if len(raw) - body_start < n * dtype.itemsize:
        raise _text_error(op, name, f"truncated: {n} vertices of {dtype.itemsize} bytes declared")
    table = np.frombuffer(raw, dtype=dtype, count=n, offset=body_start)
    return {p: table[p].astype(table[p].dtype.newbyteorder("=")) for p, _ in props}


def import_csv(path: PathLike, dtype: torch.dtype = torch.float64, device=None) -> LoadedParticles:
    """Read a file written by :func:`export_csv` back into ``(particles, Jp)``; bit-exact for the dtype it was
    written in (pass ``dtype`` = that dtype). The dimension (2 or 3) comes from the header."""
    op = "import_csv"
    name = os.fspath(path)
    if not os.path.isfile(name):
        raise FileNotFoundError(f"{op}: {name!r} does not exist (or is not a file)")
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"{op}: dtype must be torch.float32 or torch.float64, got {dtype}")
    try:
        with open(name, "r", encoding="ascii") as f:
            header = f.readline().strip().split(",")
            rows = [line.strip().split(",") for line in f if line.strip()]
    except (UnicodeDecodeError, OSError) as e:
        raise _text_error(op, name, f"{type(e).__name__}: {e}") from None
    dim = 3 if "z" in header else 2
    names, _, _ = _table(Particles.uniform(torch.zeros(0, dim, dtype=torch.float64), 1.0, 1.0, 1.0, 0.0), None)
    has_jp = "Jp" in header
    want = names + (["Jp"] if has_jp else []) + ["material"]
    if header != want:
        raise _text_error(op, name, f"header {header} is not the export_csv header {want}")
    if any(len(r) != len(want) for r in rows):
        raise _text_error(op, name, f"a row does not have {len(want)} values")
    try:
        table = np.array([[float(v) for v in r[:-1]] for r in rows], dtype=np.float64).reshape(len(rows), -1)
        material = np.array([int(r[-1]) for r in rows], dtype=np.int64)
    except ValueError as e:
        raise _text_error(op, name, f"a value is not a number ({e})") from None
    np_dtype = np.float32 if dtype == torch.float32 else np.float64
    col = {k: torch.from_numpy(table[:, i].astype(np_dtype)) for i, k in enumerate(want[:-1])}
    n = len(rows)
    axes = AXES[:dim]
    x = torch.stack([col[a] for a in axes], 1) if n else torch.zeros(0, dim, dtype=dtype)
    v = torch.stack([col["v" + a] for a in axes], 1) if n else torch.zeros(0, dim, dtype=dtype)
    mats = {k: (torch.stack([col[f"{k}{i}{j}"] for i in range(dim) for j in range(dim)], 1).reshape(n, dim, dim)
                if n else torch.zeros(0, dim, dim, dtype=dtype)) for k in ("F", "C")}
    p = Particles(x=x, mass=col["mass"], vol=col["vol"], E=col["E"], nu=col["nu"],
                  material=torch.from_numpy(material), v=v, F=mats["F"], C=mats["C"])
    Jp = col.get("Jp")
    if device is not None:
        p = Particles(**{k: getattr(p, k).to(device) for k in ("x", "mass", "vol", "E", "nu", "material", "v", "F",
                                                                "C")})
        Jp = None if Jp is None else Jp.to(device)
    return LoadedParticles(p, Jp)


def load_point_cloud(path: PathLike, dim: int = 3, dtype: Optional[torch.dtype] = None) -> torch.Tensor:
    """Positions [N, dim] (world units) from a point-cloud file, chosen by extension:

    ``.npz`` an mpmtorch particle file (its x) or an archive holding one [N, dim] array (``points`` or ``x``);
    ``.npy`` one [N, dim] array; ``.ply`` vertex x, y(, z); ``.csv`` columns x, y(, z) by header name;
    ``.xyz`` / ``.txt`` whitespace-separated rows of dim numbers. ``dim`` is 2 or 3; a 3D file read with dim=2
    is refused (rather than silently dropping z), a 2D PLY (all z = 0) read with dim=2 keeps x, y. Values keep the
    file's float dtype unless ``dtype`` is given. Raises FileNotFoundError, or ValueError naming the file.
    """
    op = "load_point_cloud"
    name = os.fspath(path)
    if dim not in DIMENSIONS:
        raise ValueError(f"{op}: dim must be 2 or 3, got {dim!r}")
    if not os.path.isfile(name):
        raise FileNotFoundError(f"{op}: {name!r} does not exist (or is not a file)")
    ext = os.path.splitext(name)[1].lower()
    if ext == ".npz":
        try:
            with np.load(name, allow_pickle=False) as data:
                keys = list(data.files)
                if FORMAT_KEY in keys:
                    a = load_particles(name).particles.x.numpy()
                else:
                    key = next((k for k in ("points", "x") if k in keys), keys[0] if len(keys) == 1 else None)
                    if key is None:
                        raise _text_error(op, name, f"no 'points' or 'x' array among {sorted(keys)}")
                    a = data[key]
        except _READ_ERRORS as e:
            raise _text_error(op, name, f"numpy cannot read it ({type(e).__name__}: {e})") from None
    elif ext == ".npy":
        try:
            a = np.load(name, allow_pickle=False)
        except _READ_ERRORS as e:
            raise _text_error(op, name, f"numpy cannot read it ({type(e).__name__}: {e})") from None
    elif ext == ".ply":
        props = read_ply(name)
        missing = [ax for ax in AXES[:dim] if ax not in props]
        if missing:
            raise _text_error(op, name, f"no vertex properties {missing}")
        if dim == 2 and "z" in props and np.any(props["z"] != 0):
            raise _text_error(op, name, "it is a 3D cloud (z != 0) but dim=2 was asked for")
        a = np.stack([props[ax] for ax in AXES[:dim]], axis=1)
    elif ext in (".csv", ".xyz", ".txt"):
        try:
            with open(name, "r", encoding="ascii") as f:
                lines = [line.strip() for line in f if line.strip() and not line.startswith("#")]
        except (UnicodeDecodeError, OSError) as e:
            raise _text_error(op, name, f"{type(e).__name__}: {e}") from None
        sep = "," if ext == ".csv" else None
        cols = None
        if lines and ext == ".csv":
            header = [h.strip() for h in lines[0].split(",")]
            if all(ax in header for ax in AXES[:dim]):
                cols = [header.index(ax) for ax in AXES[:dim]]
                lines = lines[1:]
            if dim == 2 and "z" in header:
                raise _text_error(op, name, "it has a z column but dim=2 was asked for")
        try:
            rows = [[float(v) for v in line.split(sep)] for line in lines]
        except ValueError as e:
            raise _text_error(op, name, f"a value is not a number ({e})") from None
        if cols is not None:
            rows = [[r[c] for c in cols] for r in rows]
        a = np.array(rows, dtype=np.float64).reshape(len(rows), -1) if rows else np.zeros((0, dim))
    else:
        raise ValueError(f"{op}: {name!r}: unknown point-cloud extension {ext!r} (use .npz, .npy, .ply, .csv, .xyz)")
    if a.ndim != 2 or a.shape[1] != dim:
        raise _text_error(op, name, f"points must have shape [N, {dim}], got {list(a.shape)}")
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float64)
    if not np.isfinite(a).all():
        raise _text_error(op, name, "it has non-finite coordinates")
    t = torch.from_numpy(np.ascontiguousarray(a).copy())
    return t if dtype is None else t.to(dtype)
