"""3D shapes: solids and CSG, the 3D lattice sampler, meshes (and their errors), point clouds and 3D particle files."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mpmtorch.physics.particles import Particles
from mpmtorch.shapes import meshes, solids
from mpmtorch.shapes import pointcloud_io as pio

trimesh = pytest.importorskip("trimesh", reason="mesh tests need trimesh (pip install trimesh)")

DX = 1.0 / 64


def sampled_volume(solid, dx=DX, ppc=1, **kw) -> float:
    x = solids.sample_points_3d(solid, dx, ppc=ppc, **kw)
    return x.shape[0] * dx ** 3 / ppc


@pytest.mark.parametrize("make, closed_form", [
    (lambda: solids.sphere((0.5, 0.5, 0.5), 0.3), 4.0 / 3.0 * math.pi * 0.3 ** 3),
    (lambda: solids.torus((0.5, 0.5, 0.5), 0.25, 0.1), 2 * math.pi ** 2 * 0.25 * 0.1 ** 2),
    (lambda: solids.torus((0.5, 0.5, 0.5), 0.25, 0.1, axis="x"), 2 * math.pi ** 2 * 0.25 * 0.1 ** 2),
    (lambda: solids.capsule((0.3, 0.4, 0.5), (0.7, 0.6, 0.5), 0.12),
     math.pi * 0.12 ** 2 * math.hypot(0.4, 0.2) + 4 / 3 * math.pi * 0.12 ** 3),
    (lambda: solids.box((0.5, 0.5, 0.5), (0.4, 0.3, 0.2)), 0.4 * 0.3 * 0.2),
    (lambda: solids.cylinder((0.5, 0.5, 0.5), 0.2, 0.5, axis="y"), math.pi * 0.04 * 0.5),
])
def test_volumes_match_closed_forms(make, closed_form):
    s = make()
    assert s.volume == pytest.approx(closed_form, rel=1e-12)
    assert sampled_volume(s) == pytest.approx(closed_form, rel=0.03)
    # jittered lattices sample the same volume
    assert sampled_volume(s, jitter=1.0, seed=3) == pytest.approx(closed_form, rel=0.03)


def test_lattice_spacing_ppc_and_particles():
    s = solids.box((0.5, 0.5, 0.5), 0.25)
    p = solids.sample_particles_3d(s, DX, ppc=8, density=2.0, dtype=torch.float32)
    assert isinstance(p, Particles) and p.x.shape[1] == 3 and p.x.dtype == torch.float32
    assert torch.allclose(p.vol, torch.full_like(p.vol, DX ** 3 / 8))
    assert torch.allclose(p.mass, 2.0 * p.vol)
    # ppc = 8 -> spacing dx / 2: 0.25 / (dx / 2) = 32 points per side
    assert p.n == 32 ** 3
    xs = torch.unique(p.x[:, 0].double())
    assert torch.allclose(xs[1:] - xs[:-1], torch.full((31,), DX / 2, dtype=torch.float64), atol=1e-6)
    state = p.initial_state()
    assert state.F.shape == (p.n, 3, 3) and torch.equal(state.F[0], torch.eye(3))
    # deterministic jitter
    a = solids.sample_points_3d(s, DX, 8, jitter=0.5, seed=1)
    b = solids.sample_points_3d(s, DX, 8, jitter=0.5, seed=1)
    c = solids.sample_points_3d(s, DX, 8, jitter=0.5, seed=2)
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_csg():
    big, small = solids.sphere((0.5, 0.5, 0.5), 0.3), solids.sphere((0.5, 0.5, 0.5), 0.15)
    shell = big - small
    v = 4 / 3 * math.pi * (0.3 ** 3 - 0.15 ** 3)
    assert sampled_volume(shell) == pytest.approx(v, rel=0.03)
    assert not bool(shell.contains([[0.5, 0.5, 0.5]])[0]) and bool(shell.contains([[0.5, 0.5, 0.75]])[0])
    two = solids.sphere((0.3, 0.5, 0.5), 0.1) | solids.sphere((0.7, 0.5, 0.5), 0.1)
    assert sampled_volume(two) == pytest.approx(2 * 4 / 3 * math.pi * 0.001, rel=0.04)
    assert two.bbox == pytest.approx((0.2, 0.4, 0.4, 0.8, 0.6, 0.6))
    lens = solids.intersection(solids.box((0.5, 0.5, 0.5), 0.4), solids.sphere((0.5, 0.5, 0.7), 0.3))
    inside = lens.contains(torch.tensor([[0.5, 0.5, 0.6], [0.5, 0.5, 0.3], [0.5, 0.5, 0.95]]))
    assert inside.tolist() == [True, False, False]
    moved = solids.sphere((0, 0, 0), 0.1).translated((1, 2, 3))
    assert moved.contains([[1, 2, 3.05]]).tolist() == [True] and moved.bbox[0] == pytest.approx(0.9)


def test_solid_errors():
    with pytest.raises(ValueError, match="minor_radius"):
        solids.torus(major_radius=0.1, minor_radius=0.2)
    with pytest.raises(ValueError, match="radius must be a positive"):
        solids.sphere(radius=-1)
    with pytest.raises(ValueError, match=r"\[M, 3\]"):
        solids.sphere().contains(torch.zeros(4, 2))
    with pytest.raises(ValueError, match="no lattice point"):
        solids.sample_particles_3d(solids.sphere(radius=1e-3), dx=0.1, ppc=1)
    with pytest.raises(ValueError, match="axis"):
        solids.torus(axis="w")
    with pytest.raises(TypeError, match="Solid"):
        solids.union(solids.sphere(), "ball")


# ------------------------------------------------------------------------------------------------ meshes


def test_shipped_blob_mesh():
    path = meshes.data_path(meshes.BLOB_MESH)
    import os
    assert os.path.getsize(path) < 200_000
    s = meshes.mesh_solid(path, center=(0.5, 0.5, 0.5), size=0.6, voxel_res=96)
    mesh = trimesh.load(path, force="mesh")
    assert mesh.is_watertight and s.volume == pytest.approx(abs(mesh.volume) * 0.6 ** 3, rel=1e-9)
    assert sampled_volume(s) == pytest.approx(s.volume, rel=0.03)
    assert max(s.bbox[a + 3] - s.bbox[a] for a in range(3)) == pytest.approx(0.6, abs=2 * 0.6 / 96)
    assert s.bbox[4] - s.bbox[1] == pytest.approx(0.6, abs=2 * 0.6 / 96)  # the ears make it tallest along y (up)


@pytest.mark.parametrize("ext", ["ply", "obj", "stl"])
def test_mesh_file_formats_give_the_sphere_volume(tmp_path, ext):
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    mesh.apply_translation((0.5, 0.5, 0.5))
    f = tmp_path / f"ball.{ext}"
    mesh.export(f)
    s = meshes.mesh_solid(f, voxel_res=100)
    assert s.volume == pytest.approx(mesh.volume, rel=1e-6)
    assert sampled_volume(s) == pytest.approx(mesh.volume, rel=0.02)
    assert bool(s.contains([[0.5, 0.5, 0.5]])[0]) and not bool(s.contains([[0.5, 0.5, 0.85]])[0])


def test_mesh_inward_oriented_and_axis_aligned_box():
    box = trimesh.creation.box((0.5, 0.5, 0.5))
    box.invert()  # inward normals: the signed-crossing rule still finds the inside
    s = meshes.mesh_solid(box, voxel_res=20)
    assert sampled_volume(s, dx=0.05, ppc=1, lattice_origin=(0.013, 0.017, 0.019)) == pytest.approx(0.125, rel=0.05)


def test_mesh_errors(tmp_path):
    open_mesh = trimesh.creation.icosphere(subdivisions=2)
    open_mesh.update_faces(np.arange(len(open_mesh.faces)) > 3)
    f = tmp_path / "open.ply"
    open_mesh.export(f)
    with pytest.raises(ValueError, match="not watertight"):
        meshes.mesh_solid(f)
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing here\n")
    with pytest.raises(ValueError, match="empty mesh|no triangle"):
        meshes.mesh_solid(empty)
    garbage = tmp_path / "garbage.stl"
    garbage.write_bytes(bytes(range(256)) * 7)
    with pytest.raises(ValueError, match="garbage.stl"):
        meshes.mesh_solid(garbage)
    garbage_ply = tmp_path / "garbage.ply"
    garbage_ply.write_bytes(b"\x00\xff" * 300)
    with pytest.raises(ValueError, match="garbage.ply"):
        meshes.mesh_solid(garbage_ply)
    with pytest.raises(FileNotFoundError, match="missing.ply"):
        meshes.mesh_solid(tmp_path / "missing.ply")
    with pytest.raises(ValueError, match="voxel_res"):
        meshes.mesh_solid(trimesh.creation.box(), voxel_res=1)


# ------------------------------------------------------------------------------------------------ point clouds


def random_particles_3d(n=9, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64).to(dtype)  # noqa: E731
    return Particles(x=r(n, 3), mass=r(n).abs(), vol=r(n).abs(), E=r(n).abs() * 1e4, nu=r(n) * 0.1,
                     material=torch.randint(0, 3, (n,), generator=g), v=r(n, 3), F=r(n, 3, 3), C=r(n, 3, 3))


FIELDS = ("x", "v", "F", "C", "mass", "vol", "E", "nu", "material")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
def test_3d_particle_files_round_trip_bit_exact(tmp_path, dtype):
    p = random_particles_3d(dtype=dtype)
    Jp = torch.rand(p.n, dtype=torch.float64).to(dtype)
    pio.save_particles(tmp_path / "p.npz", p, Jp=Jp)
    q, Jq = pio.load_particles(tmp_path / "p.npz")
    pio.export_csv(tmp_path / "p.csv", p, Jp=Jp)
    r, Jr = pio.import_csv(tmp_path / "p.csv", dtype=dtype)
    for got, got_jp in ((q, Jq), (r, Jr)):
        for k in FIELDS:
            a, b = getattr(got, k), getattr(p, k)
            assert a.dtype == b.dtype and torch.equal(a, b), k
        assert torch.equal(got_jp, Jp)
    pio.export_ply(tmp_path / "p.ply", p)
    props = pio.read_ply(tmp_path / "p.ply")
    x = np.stack([props["x"], props["y"], props["z"]], 1)
    assert x.dtype == p.x.numpy().dtype and np.array_equal(x, p.x.numpy())
    assert np.array_equal(props["mass"], p.mass.numpy())
    for ext in ("npz", "ply"):  # these files carry their dtype
        assert torch.equal(pio.load_point_cloud(tmp_path / f"p.{ext}"), p.x), ext
    assert torch.equal(pio.load_point_cloud(tmp_path / "p.csv", dtype=dtype), p.x)


def test_2d_text_round_trips_still_hold(tmp_path):
    g = torch.Generator().manual_seed(1)
    p = Particles.uniform(torch.randn(5, 2, generator=g, dtype=torch.float64), 1.0, 0.1, 1e4, 0.3)
    pio.export_csv(tmp_path / "p.csv", p)
    q, Jp = pio.import_csv(tmp_path / "p.csv")
    assert Jp is None and torch.equal(q.x, p.x) and torch.equal(q.F, p.initial_state().F)
    pio.export_ply(tmp_path / "p.ply", p)
    assert torch.equal(pio.load_point_cloud(tmp_path / "p.ply", dim=2), p.x)
    with pytest.raises(ValueError, match="dim"):
        pio.load_point_cloud(tmp_path / "p.ply", dim=4)


def test_binary_ply_and_xyz_point_clouds(tmp_path):
    pts = np.random.default_rng(0).normal(size=(20, 3)).astype(np.float32)
    trimesh.PointCloud(pts).export(tmp_path / "cloud.ply", encoding="binary")
    got = pio.load_point_cloud(tmp_path / "cloud.ply")
    assert got.dtype == torch.float32 and np.array_equal(got.numpy(), pts)
    np.savetxt(tmp_path / "cloud.xyz", pts.astype(np.float64), fmt="%.17g")
    assert np.array_equal(pio.load_point_cloud(tmp_path / "cloud.xyz").numpy(), pts.astype(np.float64))
    np.save(tmp_path / "cloud.npy", pts)
    assert np.array_equal(pio.load_point_cloud(tmp_path / "cloud.npy").numpy(), pts)


def test_point_cloud_shape_errors(tmp_path):
    np.save(tmp_path / "flat.npy", np.zeros((5, 2)))
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        pio.load_point_cloud(tmp_path / "flat.npy")
    (tmp_path / "bad.ply").write_bytes(b"not a ply at all")
    with pytest.raises(ValueError, match="bad.ply"):
        pio.load_point_cloud(tmp_path / "bad.ply")
    (tmp_path / "bad.csv").write_text("x,y,z\n1,2,banana\n")
    with pytest.raises(ValueError, match="not a number"):
        pio.load_point_cloud(tmp_path / "bad.csv")
    with pytest.raises(ValueError, match="unknown point-cloud extension"):
        (tmp_path / "p.las").write_bytes(b"")
        pio.load_point_cloud(tmp_path / "p.las")
    p = random_particles_3d()
    p.v = torch.zeros(p.n, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"v must have shape \[9, 3\]"):
        pio.save_particles(tmp_path / "bad.npz", p)


def test_points_solid_from_a_cloud():
    s = solids.sphere((0.5, 0.5, 0.5), 0.25)
    pts = solids.sample_points_3d(s, DX, ppc=1)
    target = meshes.points_solid(pts, voxel=DX)
    assert torch.equal(target.contains(pts), torch.ones(pts.shape[0], dtype=torch.bool))
    assert sampled_volume(target) == pytest.approx(s.volume, rel=0.03)
    assert not bool(target.contains([[0.5, 0.5, 0.9]])[0])
    with pytest.raises(ValueError, match="empty"):
        meshes.points_solid(torch.zeros(0, 3), voxel=DX)
