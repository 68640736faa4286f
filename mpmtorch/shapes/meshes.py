"""Solids from triangle meshes (PLY / OBJ / STL via trimesh) and from 3D point clouds; the mesh shipped with mpmtorch.

:func:`mesh_solid` reads a closed triangle mesh and voxelizes its inside once ("inside-out" along z): for every
column (x, y) of a voxel grid, the vertical line's crossings with the triangles are found, each signed by the
triangle's facing (up +1, down -1), and a voxel centre is inside where the signed count of crossings above it is
non-zero (the winding number along the line; for a closed, consistently oriented surface this is the parity rule,
and a mesh oriented inward works too). Columns sit a tiny irrational fraction of a voxel off the voxel centres so a
line never passes exactly through a mesh edge or vertex of a mesh with "round" coordinates. The inside test of a
point is its voxel's, so the surface is resolved to one voxel (``voxel_res`` voxels along the longest side).

A mesh must be watertight (every edge shared by exactly two faces) and non-empty; anything else, and files that do
not read as meshes, raise ValueError naming the file and the problem.

:func:`points_solid` makes a target region of a point cloud [N, 3] (e.g. from
:func:`mpmtorch.shapes.pointcloud_io.load_point_cloud`): the voxels of side ``voxel`` that hold a point.
:func:`blob_mesh` builds the small "bunny-like" blob (a sphere with two ears and a snout) saved as
``mpmtorch/data/blob.ply``; :func:`data_path` finds the shipped files.
"""

from __future__ import annotations

import math
import os
from typing import Optional, Sequence, Union

import numpy as np
import torch

from .solids import Solid, Vec3, _triple, as_points_3d

__all__ = ["mesh_solid", "load_mesh", "points_solid", "cloud_solid", "voxelize_mesh", "blob_mesh", "data_path",
           "BLOB_MESH"]

PathLike = Union[str, os.PathLike]
DEFAULT_VOXEL_RES = 128
# Voxel grids above this many cells are refused (memory: one byte per voxel).
MAX_VOXELS = 256 ** 3
# Offset of the ray columns from voxel centres, in voxels: irrational, so exact hits of mesh edges are unlikely.
COLUMN_JITTER = (math.sqrt(2.0) * 1e-5, math.sqrt(3.0) * 1e-5)
BLOB_MESH = "blob.ply"
MESH_EXTENSIONS = (".ply", ".obj", ".stl", ".off", ".glb", ".gltf")


def data_path(name: str) -> str:
    """Absolute path of a file shipped in ``mpmtorch/data`` (e.g. :data:`BLOB_MESH`)."""
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data", name)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"data_path: mpmtorch ships no data file {name!r} (looked at {path!r})")
    return path


def _trimesh():
    try:
        import trimesh
    except ImportError:  # pragma: no cover - depends on the environment
        raise ImportError("mesh files need the 'trimesh' package: pip install trimesh (or mpmtorch[mesh])") from None
    return trimesh


def load_mesh(source, name: Optional[str] = None):
    """A ``trimesh.Trimesh`` from a file path or a mesh, checked to be non-empty and watertight (ValueError)."""
    trimesh = _trimesh()
    op = "mesh_solid"
    if isinstance(source, trimesh.Trimesh):
        mesh, label = source, name or "mesh"
    else:
        path = os.fspath(source)
        label = name or path
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{op}: {path!r} does not exist (or is not a file)")
        try:
            mesh = trimesh.load(path, force="mesh", process=True)
        except Exception as e:  # trimesh raises many kinds for a file it cannot parse
            raise ValueError(f"{op}: cannot read {path!r} as a triangle mesh ({type(e).__name__}: {e})") from None
        if isinstance(mesh, trimesh.Scene):  # an empty scene: nothing to concatenate
            mesh = mesh.to_mesh() if len(mesh.geometry) else trimesh.Trimesh()
        if not isinstance(mesh, trimesh.Trimesh):
            raise ValueError(f"{op}: {path!r} holds no triangle mesh (got {type(mesh).__name__})")
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise ValueError(f"{op}: {label!r} is an empty mesh (no triangles); nothing to make a solid of")
    if not np.isfinite(mesh.vertices).all():
        raise ValueError(f"{op}: {label!r} has non-finite vertex coordinates")
    if not mesh.is_watertight:
        edges = np.sort(mesh.edges, axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        open_edges = int((counts != 2).sum())
        raise ValueError(f"{op}: {label!r} is not watertight ({open_edges} edges not shared by exactly two faces), so "
                         f"it has no inside; close it first (e.g. trimesh.repair.fill_holes) or use a closed mesh")
    return mesh


def voxelize_mesh(vertices: np.ndarray, faces: np.ndarray, lo: Sequence[float], h: float,
                  shape: Sequence[int]) -> np.ndarray:
    """Inside voxels bool [nx, ny, nz] of the closed mesh (vertices [V, 3], faces [T, 3]) on the grid of voxel
    size ``h`` whose first voxel's low corner is ``lo``: the signed-crossing rule of the module docstring."""
    nx, ny, nz = (int(s) for s in shape)
    lo = np.asarray(lo, dtype=np.float64)
    tri = vertices[faces].astype(np.float64)  # [T, 3, 3]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    keep = area != 0  # faces parallel to z are never crossed by a vertical line (edge-on)
    a, b, c, area = a[keep], b[keep], c[keep], area[keep]
    jx, jy = COLUMN_JITTER
    # Column index ranges each triangle's xy bounding box covers (columns at lo + (i + 1/2 + j) h).
    tmin = np.minimum(np.minimum(a, b), c)
    tmax = np.maximum(np.maximum(a, b), c)
    i0 = np.clip(np.ceil((tmin[:, 0] - lo[0]) / h - 0.5 - jx), 0, nx).astype(np.int64)
    i1 = np.clip(np.floor((tmax[:, 0] - lo[0]) / h - 0.5 - jx), -1, nx - 1).astype(np.int64)
    j0 = np.clip(np.ceil((tmin[:, 1] - lo[1]) / h - 0.5 - jy), 0, ny).astype(np.int64)
    j1 = np.clip(np.floor((tmax[:, 1] - lo[1]) / h - 0.5 - jy), -1, ny - 1).astype(np.int64)
    wi, wj = np.maximum(i1 - i0 + 1, 0), np.maximum(j1 - j0 + 1, 0)
    count = wi * wj
    diff = np.zeros((nx, ny, nz + 1), dtype=np.int32)
    if count.sum() > 0:
        t = np.repeat(np.arange(len(count)), count)  # one row per (triangle, column) pair
        k = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
        ii = i0[t] + k % wi[t]
        jj = j0[t] + k // wi[t]
        px = lo[0] + (ii + 0.5 + jx) * h
        py = lo[1] + (jj + 0.5 + jy) * h
        A, B, C, ar = a[t], b[t], c[t], area[t]

        def edge(P, Q):  # twice the signed area of (P, Q, p)
            return (Q[:, 0] - P[:, 0]) * (py - P[:, 1]) - (Q[:, 1] - P[:, 1]) * (px - P[:, 0])

        w0, w1, w2 = edge(B, C), edge(C, A), edge(A, B)
        s = np.sign(ar)
        hit = (w0 * s > 0) & (w1 * s > 0) & (w2 * s > 0)
        zc = (w0 * A[:, 2] + w1 * B[:, 2] + w2 * C[:, 2]) / ar
        ii, jj, zc, s = ii[hit], jj[hit], zc[hit], s[hit].astype(np.int32)
        # A crossing at height zc adds its sign to every voxel centre below it: +s at 0, -s at the first centre above.
        k_end = np.clip(np.ceil((zc - lo[2]) / h - 0.5), 0, nz).astype(np.int64)
        np.add.at(diff, (ii, jj, np.zeros_like(k_end)), s)
        np.add.at(diff, (ii, jj, k_end), -s)
    return np.cumsum(diff, axis=2)[:, :, :nz] != 0


def _grid_solid(occupied: np.ndarray, lo: np.ndarray, h: float, volume: Optional[float], name: str) -> Solid:
    occ = torch.from_numpy(np.ascontiguousarray(occupied))
    shape = torch.tensor(occupied.shape)
    lo_t = torch.as_tensor(lo, dtype=torch.float64)

    def inside(p):
        idx = torch.floor((p - lo_t.to(p.device)) / h).to(torch.int64)
        ok = ((idx >= 0) & (idx < shape.to(p.device))).all(1)
        idx = torch.minimum(idx.clamp(min=0), shape.to(p.device) - 1)
        flat = (idx[:, 0] * occupied.shape[1] + idx[:, 1]) * occupied.shape[2] + idx[:, 2]
        return ok & occ.to(p.device).reshape(-1)[flat]

    hi = lo + h * np.asarray(occupied.shape)
    if occupied.any():  # tight box of the occupied voxels
        nzi = [np.flatnonzero(occupied.any(axis=tuple(b for b in range(3) if b != a))) for a in range(3)]
        blo = [lo[a] + h * nzi[a][0] for a in range(3)]
        bhi = [lo[a] + h * (nzi[a][-1] + 1) for a in range(3)]
    else:
        blo, bhi = list(lo), list(hi)
    return Solid(inside, (*blo, *bhi), volume, name)


def mesh_solid(source, center: Optional[Vec3] = None, size: Optional[float] = None,
               voxel_res: int = DEFAULT_VOXEL_RES, name: Optional[str] = None) -> Solid:
    """The inside of a closed triangle mesh as a :class:`Solid`, voxelized (module docstring).

    Args:
        source: a mesh file path (PLY, OBJ, STL, ... read by trimesh) or a ``trimesh.Trimesh``.
        center: where the centre of the mesh's bounding box goes (world units); default: the mesh stays put.
        size: the longest side of the mesh's bounding box after uniform scaling (world units); default: unscaled.
        voxel_res: voxels along the longest side (the resolution of the inside test).
    ``volume`` is the mesh's exact enclosed volume (after scaling). Raises FileNotFoundError, or ValueError for an
    unreadable file, an empty mesh or a mesh that is not watertight.
    """
    op = "mesh_solid"
    if int(voxel_res) != voxel_res or voxel_res < 2:
        raise ValueError(f"{op}: voxel_res must be an integer >= 2, got {voxel_res!r}")
    mesh = load_mesh(source, name)
    label = name or (os.path.basename(os.fspath(source)) if not hasattr(source, "faces") else "mesh")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    vlo, vhi = v.min(0), v.max(0)
    extent = float((vhi - vlo).max())
    if not extent > 0:
        raise ValueError(f"{op}: {label!r} has zero extent")
    scale = 1.0 if size is None else float(size) / extent
    if size is not None and not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"{op}: size must be a positive finite number, got {size!r}")
    mid = 0.5 * (vlo + vhi)
    target = mid if center is None else np.asarray(_triple(f"{op}: center", center))
    v = (v - mid) * scale + target
    h = extent * scale / int(voxel_res)
    vlo, vhi = v.min(0), v.max(0)
    shape = np.maximum(np.ceil((vhi - vlo) / h).astype(np.int64), 1) + 2  # one empty voxel layer around
    if int(np.prod(shape)) > MAX_VOXELS:
        raise ValueError(f"{op}: voxel_res {voxel_res} makes {int(np.prod(shape)):,} voxels (limit {MAX_VOXELS:,})")
    lo = vlo - h
    occupied = voxelize_mesh(v, np.asarray(mesh.faces), lo, h, shape)
    return _grid_solid(occupied, lo, h, abs(float(mesh.volume)) * scale ** 3, f"mesh({label})")


def points_solid(points, voxel: float, name: str = "points") -> Solid:
    """A target region from a point cloud [N, 3]: the cubes of side ``voxel`` (on a lattice through the first
    point's cube) that hold at least one point. Pick ``voxel`` about the cloud's point spacing."""
    op = "points_solid"
    p = as_points_3d(points, op).cpu().numpy()
    if p.shape[0] == 0:
        raise ValueError(f"{op}: the point cloud is empty; nothing to make a solid of")
    if not np.isfinite(p).all():
        raise ValueError(f"{op}: the point cloud has non-finite coordinates")
    if not (isinstance(voxel, (int, float)) and math.isfinite(voxel) and voxel > 0):
        raise ValueError(f"{op}: voxel must be a positive finite number (world units), got {voxel!r}")
    h = float(voxel)
    lo = p.min(0) - 0.5 * h
    shape = np.floor((p.max(0) - lo) / h).astype(np.int64) + 1
    if int(np.prod(shape)) > MAX_VOXELS:
        raise ValueError(f"{op}: voxel {voxel} makes {int(np.prod(shape)):,} voxels (limit {MAX_VOXELS:,}); use a "
                         f"larger voxel")
    occupied = np.zeros(tuple(shape), dtype=bool)
    idx = np.minimum(np.floor((p - lo) / h).astype(np.int64), shape - 1)
    occupied[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return _grid_solid(occupied, lo, h, None, name)


def cloud_solid(path: PathLike, voxel: float, center: Optional[Vec3] = None, size: Optional[float] = None) -> Solid:
    """:func:`points_solid` of a 3D point-cloud file (PLY, CSV, XYZ, NPY, NPZ: read by
    :func:`mpmtorch.shapes.pointcloud_io.load_point_cloud`), first placed like :func:`mesh_solid`: the centre of its
    bounding box moved to ``center`` and its longest side scaled to ``size`` (defaults: as in the file). ``voxel``
    is in world units after the placing; pick about the cloud's point spacing there."""
    from .pointcloud_io import load_point_cloud

    op = "cloud_solid"
    name = os.path.basename(os.fspath(path))
    p = load_point_cloud(path, dim=3, dtype=torch.float64).numpy()
    if p.shape[0] == 0:
        raise ValueError(f"{op}: {name!r} holds no points; nothing to make a solid of")
    lo, hi = p.min(0), p.max(0)
    extent = float((hi - lo).max())
    if size is not None:
        if not (isinstance(size, (int, float)) and math.isfinite(size) and size > 0):
            raise ValueError(f"{op}: size must be a positive finite number, got {size!r}")
        if not extent > 0:
            raise ValueError(f"{op}: {name!r} has zero extent (all its points coincide); it cannot be scaled to a size")
    scale = 1.0 if size is None else float(size) / extent
    mid = 0.5 * (lo + hi)
    target = mid if center is None else np.asarray(_triple(f"{op}: center", center))
    return points_solid((p - mid) * scale + target, voxel, name=f"cloud({name})")


def blob_mesh(subdivisions: int = 4):
    """The shipped test mesh: a unit icosphere (subdivision 4: 2562 vertices, 5120 faces) pushed out radially into a
    round body with two ears (up, +y) and a snout (+z) (star-shaped, so it stays closed and free of
    self-intersections). Returns a ``trimesh.Trimesh`` whose bounding
    box is centred at 0 with a longest side of 1."""
    trimesh = _trimesh()
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    u = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)

    def bump(direction, height, width):
        d = np.asarray(direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        return height * np.exp(-(1.0 - u @ d) / width)

    # World y is up: ears up and slightly back, the snout toward +z (the front view's viewer).
    r = (1.0 + bump((0.35, 1.0, -0.25), 0.9, 0.02) + bump((-0.35, 1.0, -0.25), 0.9, 0.02)
         + bump((0.0, -0.1, 1.0), 0.25, 0.05) + 0.05 * np.sin(3.0 * u[:, 0]) * np.cos(2.0 * u[:, 2]))
    r = r * np.where(u[:, 1] < 0, 1.0 - 0.15 * u[:, 1] ** 2, 1.0)  # a flatter bottom to sit on
    v = u * r[:, None]
    v = (v - 0.5 * (v.min(0) + v.max(0))) / float((v.max(0) - v.min(0)).max())
    return trimesh.Trimesh(vertices=v, faces=mesh.faces, process=True)
