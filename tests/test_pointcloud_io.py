"""Particle files: bit-exact round trips in both dtypes, atomic writes, PLY/CSV exports, and every refused file
(truncated, random bytes, pickled, not ours, newer version, missing / unknown keys, wrong shapes or dtypes)."""

from __future__ import annotations

import io
import os
import pickle
import zipfile

import numpy as np
import pytest
import torch

from mpmtorch.shapes import pointcloud_io as pio
from mpmtorch.physics.particles import Particles

from conftest import DTYPES


def random_particles(n=50, dtype=torch.float64, seed=0, with_state=True) -> Particles:
    g = torch.Generator().manual_seed(seed)

    def r(*shape):
        # Values with full mantissas, so a lossy round trip could not hide.
        return torch.randn(*shape, generator=g, dtype=torch.float64).to(dtype) * 1.2345678901234567

    p = Particles(x=r(n, 2), mass=r(n).abs(), vol=r(n).abs(), E=r(n).abs() * 1e4, nu=r(n) * 0.1,
                  material=torch.randint(0, 3, (n,), generator=g, dtype=torch.int64))
    if with_state:
        p.v, p.F, p.C = r(n, 2), r(n, 2, 2), r(n, 2, 2)
    return p


def bits(t: torch.Tensor) -> bytes:
    return t.contiguous().numpy().tobytes()


def assert_same(a: Particles, b: Particles):
    for name in ("x", "v", "F", "C", "mass", "vol", "E", "nu", "material"):
        ta, tb = getattr(a, name), getattr(b, name)
        assert ta.dtype == tb.dtype and ta.shape == tb.shape and bits(ta) == bits(tb), name


def write_npz(path, **arrays):
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def good_arrays(n=5, dtype=np.float64):
    return {"mpmtorch_format": np.array("particles"), "version": np.array(1, dtype=np.int64),
            "x": np.zeros((n, 2), dtype), "v": np.zeros((n, 2), dtype), "F": np.zeros((n, 2, 2), dtype),
            "C": np.zeros((n, 2, 2), dtype), "mass": np.ones(n, dtype), "vol": np.ones(n, dtype),
            "E": np.ones(n, dtype), "nu": np.zeros(n, dtype), "material": np.zeros(n, np.int64)}


@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
@pytest.mark.parametrize("compress", [False, True], ids=["plain", "compressed"])
def test_round_trip_bit_exact(tmp_path, dtype, compress):
    p = random_particles(dtype=dtype)
    p.x[0, 0] = float("nan")  # even non-finite values survive unchanged
    p.x[1, 1] = float("inf")
    Jp = torch.rand(p.n, dtype=dtype)
    f = tmp_path / "set.npz"
    pio.save_particles(f, p, Jp=Jp, compress=compress)
    q, Jq = pio.load_particles(f)
    assert_same(p, q)
    assert bits(Jp) == bits(Jq)


def test_defaults_are_written_and_jp_optional(tmp_path):
    p = random_particles(dtype=torch.float32, with_state=False)
    f = tmp_path / "rest.npz"
    pio.save_particles(f, p)
    q, Jp = pio.load_particles(f)
    assert Jp is None
    assert torch.equal(q.v, torch.zeros(p.n, 2)) and torch.equal(q.C, torch.zeros(p.n, 2, 2))
    assert torch.equal(q.F, torch.eye(2).expand(p.n, 2, 2))
    assert bits(q.x) == bits(p.x)


def test_empty_set_round_trips(tmp_path):
    p = random_particles(n=0)
    f = tmp_path / "empty.npz"
    pio.save_particles(f, p)
    assert pio.load_particles(f).particles.n == 0


def test_atomic_write_keeps_old_file_on_failure(tmp_path):
    f = tmp_path / "set.npz"
    pio.save_particles(f, random_particles(seed=1))
    before = f.read_bytes()
    bad = random_particles(seed=2)
    bad.mass = bad.mass[:-1]  # wrong shape: refused before anything is written
    with pytest.raises(ValueError, match="mass must have shape"):
        pio.save_particles(f, bad)
    with pytest.raises(RuntimeError):
        with pio.atomic_writer(f) as out:
            out.write(b"half a file")
            raise RuntimeError("crash mid-write")
    assert f.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["set.npz"]  # no temporary files left behind


def test_save_refuses_mixed_dtypes(tmp_path):
    p = random_particles()
    p.mass = p.mass.float()
    with pytest.raises(TypeError, match="mass must have dtype torch.float64"):
        pio.save_particles(tmp_path / "x.npz", p)


def test_truncated_file(tmp_path):
    f = tmp_path / "set.npz"
    pio.save_particles(f, random_particles(n=500))
    data = f.read_bytes()
    for cut in (len(data) // 2, 100, 10, 0):
        g = tmp_path / f"cut{cut}.npz"
        g.write_bytes(data[:cut])
        with pytest.raises(ValueError, match=f"cut{cut}.npz.*not a readable mpmtorch particle file"):
            pio.load_particles(g)


def test_corrupt_member(tmp_path):
    f = tmp_path / "set.npz"
    pio.save_particles(f, random_particles(n=500))
    data = bytearray(f.read_bytes())
    i = data.find(b"x.npy") + 200  # inside the x array's data: the CRC check fails
    data[i] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="truncated, corrupt or pickled"):
        pio.load_particles(f)


def test_random_bytes(tmp_path):
    f = tmp_path / "noise.npz"
    f.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(ValueError, match="noise.npz"):
        pio.load_particles(f)


class Boom:
    """Unpickling this would run code; the loader must refuse before that."""

    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


def test_pickle_file_is_refused(tmp_path):
    f = tmp_path / "evil.npz"
    f.write_bytes(pickle.dumps({"x": Boom()}))
    with pytest.raises(ValueError, match="evil.npz"):
        pio.load_particles(f)


def test_pickled_member_is_refused(tmp_path):
    arrays = good_arrays()
    arrays["x"] = np.array([Boom(), 1], dtype=object)  # np.savez pickles object arrays
    f = tmp_path / "evil.npz"
    write_npz(f, **arrays)
    with pytest.raises(ValueError, match="evil.npz.*pickled"):
        pio.load_particles(f)


def test_single_npy_is_refused(tmp_path):
    f = tmp_path / "array.npz"
    with open(f, "wb") as out:
        np.save(out, np.zeros(3))
    with pytest.raises(ValueError, match="single .npy array"):
        pio.load_particles(f)


def test_foreign_npz_is_refused(tmp_path):
    f = tmp_path / "foreign.npz"
    write_npz(f, positions=np.zeros((4, 2)))
    with pytest.raises(ValueError, match="no 'mpmtorch_format' marker"):
        pio.load_particles(f)
    arrays = good_arrays()
    arrays["mpmtorch_format"] = np.array("mesh")
    write_npz(f, **arrays)
    with pytest.raises(ValueError, match="expected 'particles'"):
        pio.load_particles(f)


def test_newer_version_is_refused(tmp_path):
    arrays = good_arrays()
    arrays["version"] = np.array(2, dtype=np.int64)
    f = tmp_path / "v2.npz"
    write_npz(f, **arrays)
    with pytest.raises(ValueError, match="version 2 is not supported"):
        pio.load_particles(f)


@pytest.mark.parametrize("key", ["x", "F", "mass", "material", "version"])
def test_missing_key(tmp_path, key):
    arrays = good_arrays()
    del arrays[key]
    f = tmp_path / "missing.npz"
    write_npz(f, **arrays)
    with pytest.raises(ValueError, match=f"missing arrays \\['{key}'\\]|no '{key}' key"):
        pio.load_particles(f)


def test_unknown_key(tmp_path):
    f = tmp_path / "extra.npz"
    write_npz(f, **good_arrays(), spin=np.zeros(5))
    with pytest.raises(ValueError, match="unknown arrays \\['spin'\\]"):
        pio.load_particles(f)


@pytest.mark.parametrize("key, value, message", [
    ("x", np.zeros((5, 3)), r"x must have shape \[N, 2\]"),
    ("v", np.zeros((4, 2)), r"v must have shape \[5, 2\]"),
    ("F", np.zeros((5, 4)), r"F must have shape \[5, 2, 2\]"),
    ("mass", np.ones(6), r"mass must have shape \[5\]"),
    ("nu", np.zeros(5, np.float32), "nu must have dtype float64"),
    ("material", np.zeros(5, np.float64), "material must have dtype int64"),
    ("x", np.zeros((5, 2), np.int64), "x must be float32 or float64"),
    ("version", np.array([1, 2]), "integer scalar"),
])
def test_wrong_shapes_and_dtypes(tmp_path, key, value, message):
    arrays = good_arrays()
    arrays[key] = value
    f = tmp_path / "bad.npz"
    write_npz(f, **arrays)
    with pytest.raises(ValueError, match=message):
        pio.load_particles(f)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.npz"):
        pio.load_particles(tmp_path / "nothing.npz")


@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
def test_ply_export(tmp_path, dtype):
    p = random_particles(n=7, dtype=dtype)
    f = tmp_path / "set.ply"
    pio.export_ply(f, p)
    lines = f.read_text().splitlines()
    end = lines.index("end_header")
    kind = "float" if dtype == torch.float32 else "double"
    assert lines[0] == "ply" and "format ascii 1.0" in lines
    assert "element vertex 7" in lines and f"property {kind} mass" in lines
    rows = np.array([[float(v) for v in line.split()] for line in lines[end + 1:]])
    assert rows.shape == (7, 4) and np.all(rows[:, 2] == 0)
    npdt = np.float32 if dtype == torch.float32 else np.float64
    assert np.array_equal(rows[:, :2].astype(npdt), p.x.numpy()) and np.array_equal(rows[:, 3].astype(npdt),
                                                                                    p.mass.numpy())


def test_csv_export(tmp_path):
    p = random_particles(n=6)
    Jp = torch.rand(6, dtype=torch.float64)
    f = tmp_path / "set.csv"
    pio.export_csv(f, p, Jp=Jp)
    text = f.read_text().splitlines()
    header = text[0].split(",")
    assert header[:4] == ["x", "y", "vx", "vy"] and header[-2:] == ["Jp", "material"]
    data = np.loadtxt(io.StringIO("\n".join(text[1:])), delimiter=",")
    assert np.array_equal(data[:, 0], p.x[:, 0].numpy()) and np.array_equal(data[:, header.index("F10")],
                                                                            p.F[:, 1, 0].numpy())
    assert np.array_equal(data[:, -1].astype(np.int64), p.material.numpy())
    assert np.array_equal(data[:, -2], Jp.numpy())


def test_file_is_a_plain_zip_of_npy(tmp_path):
    f = tmp_path / "set.npz"
    pio.save_particles(f, random_particles(n=3))
    with zipfile.ZipFile(f) as z:
        assert sorted(z.namelist()) == sorted(f"{k}.npy" for k in good_arrays())
