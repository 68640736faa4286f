"""Reliability (issue #16): a run directory has one owner, nothing is written into a run before every check has
passed, checkpoints and files cannot lie, and runs that optimized nothing say so with a non-zero exit.

Real processes where it matters: two concurrent ``mpmtorch-morph`` processes, a process holding the lock and killed
with SIGKILL, and runs killed with SIGKILL at their write points (the process kills itself between writing a
temporary file and renaming it into place). Corrupt and hostile files are built here. docs/reliability.md (written
by scripts/reliability_table.py) tabulates the same cases."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import zipfile

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from mpmtorch.app import build
from mpmtorch.app.config import ConfigError, register_configs
from mpmtorch.app.morph import RunFailedError, run_morph
from mpmtorch.app.outputs import RunDirectoryError, load_controls
from mpmtorch.app.rundir import LOCK_NAME, RunDirectoryLockedError
from mpmtorch.app.simulate import run_simulate
from mpmtorch.control.checkpoint import CheckpointError, content_digest, load_checkpoint
from mpmtorch.physics.grid import Grid
from mpmtorch.physics.particles import Particles
from mpmtorch.physics.simulator import Simulator
from mpmtorch.physics.stability import cfl_dt
from mpmtorch.shapes import primitives as shp
from mpmtorch.shapes.pointcloud_io import load_particles, load_point_cloud, save_particles

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
CONFIG_DIR = os.path.abspath(os.path.join(os.path.dirname(build.__file__), "..", "configs"))
from reliability_probes import HOLD_LOCK, KILL_AT_WRITE, TINY  # noqa: E402  (tests/ is on sys.path)


@pytest.fixture(scope="module", autouse=True)
def _registered():
    register_configs()
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def _compose(overrides, name="morph"):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name=name, overrides=overrides)


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    env["OMP_NUM_THREADS"] = "1"
    return env


def _morph_process(args, code=None):
    cmd = [sys.executable] + (["-c", code] if code else ["-m", "mpmtorch.app.morph"]) + list(args)
    return subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _cli_args(root, run_name, extra=()):
    return [f"output_root={root}", f"run_name={run_name}", *TINY, *extra]


def _snapshot(d):
    """name -> bytes of every file under d (the lock file aside: it records its owners)."""
    out = {}
    for base, _, files in os.walk(d):
        for f in files:
            if f != LOCK_NAME:
                p = os.path.join(base, f)
                out[os.path.relpath(p, d)] = open(p, "rb").read()
    return out


def _controls_equal(a_dir, b_dir):
    a, b = (load_controls(os.path.join(d, "controls.pt")) for d in (a_dir, b_dir))
    return a.steps == b.steps and all(torch.equal(u, w) for k in a.steps
                                      for u, w in zip(a.parameters_at(k), b.parameters_at(k)))


def _metrics(d):
    return json.load(open(os.path.join(d, "metrics.json")))


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run of TINY (in this process)."""
    out = str(tmp_path_factory.mktemp("ref") / "run")
    run_morph(_compose(TINY), out)
    return out


def _one_line(exc, *needles):
    msg = str(exc)
    assert "\n" not in msg, msg
    for n in needles:
        assert n in msg, (n, msg)


# ------------------------------------------------------------------------------------ 1, 3: owners and Hydra


def test_two_runs_with_the_same_run_name_do_not_mix(tmp_path):
    """Item 1 and 3: two real processes started together into one run directory: one runs, the other is refused
    (by the lock, or, if the first is already done, by the finished run); the files are the winner's alone. A third,
    refused, plain run leaves Hydra's .hydra/ files and the run's files as they were."""
    procs = {seed: _morph_process(_cli_args(tmp_path, "same", [f"seed={seed}"])) for seed in (1, 2)}
    out = {seed: p.communicate(timeout=600) for seed, p in procs.items()}
    codes = {seed: p.returncode for seed, p in procs.items()}
    assert sorted(codes.values())[0] == 0 and sorted(codes.values())[1] != 0, (codes, out)
    winner = next(s for s, c in codes.items() if c == 0)
    loser = 3 - winner
    assert "in use by another mpmtorch run (pid" in out[loser][1] or "already holds a run" in out[loser][1], out[loser]
    run = tmp_path / "same"
    assert f"seed: {winner}" in (run / "config_resolved.yaml").read_text()
    overrides = (run / ".hydra" / "overrides.yaml").read_text()
    assert f"seed={winner}" in overrides and f"seed={loser}" not in overrides
    assert f"seed: {winner}" in (run / ".hydra" / "config.yaml").read_text()
    assert (run / ".hydra" / "hydra.yaml").exists()
    before = _snapshot(run)
    third = _morph_process(_cli_args(tmp_path, "same", ["seed=3"]))
    _, err = third.communicate(timeout=600)
    assert third.returncode != 0 and "already holds a run" in err, err
    assert _snapshot(run) == before


def test_a_live_owner_refuses_others_and_a_killed_one_is_taken_over(tmp_path, capfd):
    """Item 1: the lock names its owner; kill -9 of the owner releases it (the kernel drops the flock)."""
    out = str(tmp_path / "run")
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, out], cwd=ROOT, env=_env(), stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(RunDirectoryLockedError) as err:
            run_morph(_compose(TINY), out)
        _one_line(err.value, f"pid {holder.pid} on host ", "started ", out)
        assert _snapshot(out) == {}
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=60)
    capfd.readouterr()
    run_morph(_compose(TINY), out)
    assert f"taking over the lock left by a run that is gone (pid {holder.pid}" in capfd.readouterr().err
    assert open(os.path.join(out, LOCK_NAME)).read() == ""  # released cleanly


# ------------------------------------------------------------------------------------ kill -9 at write points


def test_kill_9_at_write_points_then_resume_is_bit_identical(tmp_path, reference, capfd):
    """Items 1, 5, 9: real runs killed with SIGKILL while writing a checkpoint, the initial state and the metrics.
    Each resumes (or, killed before its first checkpoint, restarts) to the uninterrupted run's controls and metrics,
    its initial loss is the run's, and the killed writer's temporary files are gone."""
    points = {"checkpoint": ("checkpoint_stage1.pt", 2), "initial": ("initial.npz", 1),
              "metrics": ("metrics.json", 1)}
    procs = {k: _morph_process([name, str(nth), *_cli_args(tmp_path, k)], code=KILL_AT_WRITE)
             for k, (name, nth) in points.items()}
    for k, p in procs.items():
        p.communicate(timeout=600)
        assert p.returncode == -signal.SIGKILL, k
    temps = {k: [f for f in os.listdir(tmp_path / k) if f.startswith(".") and f != LOCK_NAME and f != ".hydra"]
             for k in points}
    assert any(f.startswith(".tmp-") and f.endswith(".pt") for f in temps["checkpoint"]), temps
    assert any(f.startswith(".initial.npz.") and f.endswith(".tmp") for f in temps["initial"]), temps
    assert any(f.startswith(".metrics.json.") and f.endswith(".tmp") for f in temps["metrics"]), temps
    ref = _metrics(reference)
    for k in points:
        out = str(tmp_path / k)
        if k == "initial":  # killed before its first checkpoint: nothing to resume, a plain run starts it
            with pytest.raises(RunDirectoryError, match="nothing to resume"):
                run_morph(_compose(TINY + ["resume=true"]), out)
            run_morph(_compose(TINY), out)
        else:
            capfd.readouterr()
            run_morph(_compose(TINY + ["resume=true"]), out)
            assert f"pid {procs[k].pid}" in capfd.readouterr().err  # the stale lock was recognised
        assert _controls_equal(reference, out), k
        m = _metrics(out)
        assert m["loss"] == ref["loss"] and m["iterations"] == ref["iterations"], k
        assert m["initial_loss"] == ref["initial_loss"], k
        left = [f for f in os.listdir(out) if f.startswith(".tmp-") or (f.startswith(".") and f.endswith(".tmp"))]
        assert left == [], (k, left)


def test_resumed_run_reports_the_runs_initial_loss(tmp_path, reference, monkeypatch):
    """Item 5: interrupted after its first iteration, the resumed run's initial_loss is the run's."""
    import mpmtorch.app.morph as morph_app

    class Killed(Exception):
        pass

    real = morph_app.save_checkpoint

    def dying(*a, **k):
        real(*a, **k)
        raise Killed()

    out = str(tmp_path / "run")
    monkeypatch.setattr(morph_app, "save_checkpoint", dying)
    with pytest.raises(Killed):
        run_morph(_compose(TINY), out)
    monkeypatch.setattr(morph_app, "save_checkpoint", real)
    m = run_morph(_compose(TINY + ["resume=true"]), out)
    assert m["initial_loss"] == _metrics(reference)["initial_loss"]
    assert m["stages"][0]["initial_loss_terms"] == _metrics(reference)["stages"][0]["initial_loss_terms"]


# ------------------------------------------------------------------------------------ 2, 4, 6: refusals write nothing


@pytest.fixture
def finished(tmp_path, reference):
    import shutil

    out = str(tmp_path / "run")
    shutil.copytree(reference, out)
    return out


def test_refused_resume_with_a_changed_config_writes_nothing_and_names_the_keys(finished):
    """Items 2 and 6."""
    before = _snapshot(finished)
    with pytest.raises(CheckpointError) as err:
        run_morph(_compose(TINY + ["resume=true", "material.E=50", "control.mode=add", "optim.step_size=0.25"]),
                  finished)
    _one_line(err.value, "material.E: 100.0 -> 50.0", "optim.step_size: 0.5 -> 0.25", finished)
    assert _snapshot(finished) == before


def test_settings_that_cannot_change_the_result_do_not_block_a_resume(finished):
    """Item 6: threads, logging and progress differ; the resume goes on."""
    m = run_morph(_compose(TINY + ["resume=true", "sim.threads=2", "logging.progress=true", "logging.fps=7",
                                   "run_name=other"]), finished)
    assert m["iterations"] == 2


def test_resume_of_a_directory_without_a_checkpoint_is_refused(tmp_path):
    """Item 4: a simulate run (no checkpoint) and an empty directory have nothing to resume."""
    sim_dir = str(tmp_path / "sim")
    run_simulate(_compose(["sim.n_cells=16", "sim.steps=5", "logging=quiet"], name="simulate"), sim_dir)
    before = _snapshot(sim_dir)
    with pytest.raises(RunDirectoryError) as err:
        run_morph(_compose(TINY + ["resume=true"]), sim_dir)
    _one_line(err.value, "nothing to resume", "metrics.json", "no checkpoint_stage")
    assert _snapshot(sim_dir) == before
    with pytest.raises(RunDirectoryError, match="nothing to resume"):
        run_morph(_compose(TINY + ["resume=true"]), str(tmp_path / "fresh"))


# ------------------------------------------------------------------------------------ 7, 8: files that cannot lie


def _resave(path, data, digest=True):
    if digest:
        data["sha256"] = content_digest(data)
    torch.save(data, path)


def test_corrupt_checkpoints_are_refused(finished):
    """Item 7: 200 XOR-ed bytes, single flipped bytes anywhere, and a crafted solver.iteration = -5."""
    path = os.path.join(finished, "checkpoint_stage1.pt")
    raw = open(path, "rb").read()
    original = torch.load(path, weights_only=True)
    fp = original["fingerprint"]
    bad = bytearray(raw)
    mid = len(raw) // 2
    for i in range(mid, mid + 200):
        bad[i] ^= 0xA5
    open(path, "wb").write(bytes(bad))
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path, fp)
    _one_line(err.value, path)
    # A flipped byte anywhere: refused, or (a byte no field depends on, e.g. zip padding) the same content.
    for i in range(0, len(raw), max(1, len(raw) // 60)):
        flipped = bytearray(raw)
        flipped[i] ^= 0x01
        open(path, "wb").write(bytes(flipped))
        try:
            data = load_checkpoint(path, fp)
        except CheckpointError as exc:
            _one_line(exc, path)
            continue
        assert content_digest(data) == original["sha256"], i
    # The whole run refuses it too, and writes nothing.
    open(path, "wb").write(bytes(bad))
    before = _snapshot(finished)
    with pytest.raises(CheckpointError):
        run_morph(_compose(TINY + ["resume=true"]), finished)
    assert _snapshot(finished) == before
    # A consistent checksum does not make a wrong value right.
    data = dict(original)
    data["solver"] = dict(original["solver"], iteration=-5)
    _resave(path, data)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path, fp)
    _one_line(err.value, path, "field 'solver.iteration' must be an integer >= 0, got -5")
    # And an edited value without a matching checksum is refused for the checksum.
    data = dict(original)
    data["solver"] = dict(original["solver"], iteration=1)
    _resave(path, data, digest=False)
    with pytest.raises(CheckpointError, match="checksum"):
        load_checkpoint(path, fp)


@pytest.mark.parametrize("edit,field", [
    (lambda d: d["solver"].update(iteration="x"), "solver.iteration"),
    (lambda d: d["solver"].update(history=[{"bogus": 1}]), "solver.history[0]"),
    (lambda d: d["solver"]["history"][0].update(loss="low"), "solver.history[0].loss"),
    (lambda d: d["controls"]["controls"]["F"]["controls"].update(abc=torch.zeros(3, 2, 2)), "controls.controls['F']"),
    (lambda d: d["controls"]["controls"]["F"]["controls"].update({0: [1, 2, 3]}), "controls.controls['F'].controls[0]"),
    (lambda d: d.update(controls=[1, 2, 3]), "controls"),
    (lambda d: d["extra"].update(done="yes"), "extra.done"),
    (lambda d: d["fingerprint"].update(n_particles=-1), "fingerprint.n_particles"),
])
def test_checkpoint_fields_of_the_wrong_type_are_named(finished, edit, field):
    """Item 8: a checkpoint with a valid checksum but a wrong field: one line naming the file and the field."""
    path = os.path.join(finished, "checkpoint_stage1.pt")
    data = torch.load(path, weights_only=True)
    fp = dict(data["fingerprint"])
    edit(data)
    _resave(path, data)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path, fp)
    _one_line(err.value, path, f"field '{field}")


@pytest.mark.parametrize("payload,field", [
    ({"format": "mpmtorch-controls", "version": 3, "controls": [1, 2, 3]}, "field 'controls' must be a dict"),
    ({"format": "mpmtorch-controls", "version": 3, "controls": {"kind": "F", "mode": "add",
                                                                "controls": {"abc": torch.zeros(2, 2, 2)}}},
     "field 'controls.controls' has a key that is not a control step"),
    ({"format": "mpmtorch-controls", "version": 3, "controls": {"kind": "F", "mode": "add",
                                                                "controls": {0: torch.full((2, 2, 2), 1e400)}}},
     "field 'controls.controls[0]' holds non-finite values"),
    ({"mode": "add", "controls": [1, 2, 3]}, "field 'controls.controls' must be a dict"),
    ({"mode": "twist", "controls": {}}, "field 'mode' must be one of"),
])
def test_controls_files_of_the_wrong_type_are_named(tmp_path, payload, field):
    """Item 8: controls files (built here) with wrong field types: one line naming the file and the field."""
    path = str(tmp_path / "controls.pt")
    if payload.get("format"):
        payload["sha256"] = content_digest(payload)
    torch.save(payload, path)
    with pytest.raises(ValueError) as err:
        load_controls(path)
    _one_line(err.value, path, field)


def test_a_controls_file_with_a_flipped_byte_is_refused(finished):
    """Item 7 for controls.pt: the checksum catches what the zip format does not."""
    path = os.path.join(finished, "controls.pt")
    original = load_controls(path)
    raw = bytearray(open(path, "rb").read())
    refused = 0
    for i in range(0, len(raw), max(1, len(raw) // 40)):
        flipped = bytearray(raw)
        flipped[i] ^= 0x01
        open(path, "wb").write(bytes(flipped))
        try:
            got = load_controls(path)
        except ValueError as exc:
            _one_line(exc, path)
            refused += 1
            continue
        assert all(torch.equal(u, w) for u, w in zip(got.parameters(), original.parameters())), i
    assert refused > 0


def _npz_claiming_rows(path, rows):
    """A particle npz whose x.npy header claims ``rows`` rows but holds 5."""
    arrays = {"mpmtorch_format": np.array("particles"), "version": np.array(1, dtype=np.int64)}
    n = 5
    for k, shape in {"x": (n, 2), "v": (n, 2), "F": (n, 2, 2), "C": (n, 2, 2), "mass": (n,), "vol": (n,), "E": (n,),
                     "nu": (n,)}.items():
        arrays[k] = np.ones(shape)
    arrays["material"] = np.zeros(n, np.int64)
    with zipfile.ZipFile(path, "w") as z:
        for k, a in arrays.items():
            buf = io.BytesIO()
            if k == "x":
                np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False,
                                                           "shape": (rows, 2)})
                buf.write(a.tobytes())
            else:
                np.lib.format.write_array(buf, a)
            z.writestr(k + ".npy", buf.getvalue())


def test_hostile_particle_files_are_named(tmp_path):
    """Item 8: an npz header claiming 1e12 rows, a body of N = 0, a body with v = inf (and a truncated file, a body
    outside the domain): one line naming the file and the field, through the library and through a run."""
    huge = str(tmp_path / "huge.npz")
    _npz_claiming_rows(huge, 10**12)
    for load in (load_particles, load_point_cloud):
        with pytest.raises(ValueError) as err:
            load(huge)
        _one_line(err.value, huge, "'x'", "header claims shape [1000000000000, 2]")
    empty = str(tmp_path / "empty.npz")
    body = shp.sample_particles(shp.disk((0.5, 0.5), 0.3), 1 / 16, ppc=2)
    save_particles(empty, Particles(x=body.x[:0], mass=body.mass[:0], vol=body.vol[:0], E=body.E[:0],
                                    nu=body.nu[:0], material=body.material[:0]))
    fast = str(tmp_path / "fast.npz")
    body.v = torch.zeros(body.n, 2, dtype=body.x.dtype)
    body.v[3, 0] = float("inf")
    save_particles(fast, body)
    truncated = str(tmp_path / "truncated.npz")
    open(truncated, "wb").write(open(fast, "rb").read()[:300])
    outside = str(tmp_path / "outside.npz")
    body.v = None
    body.x[0, 0] = 1.5
    save_particles(outside, body)
    for path, field in ((empty, "field 'x' holds no particles (N = 0)"), (fast, "field 'v' holds non-finite"),
                        (truncated, "is not a readable mpmtorch particle file"),
                        (outside, "'scene.body.path': 1 of the particles")):
        out = str(tmp_path / os.path.basename(path)[:-4])
        with pytest.raises(ValueError) as err:
            run_morph(_compose(TINY + ["scene=file", f"scene.body.path={path}", "target=disk"]), out)
        _one_line(err.value, path, field)
        assert _snapshot(out) == {}


# ------------------------------------------------------------------------------------ 9: temporaries and umask


def test_files_follow_the_umask_and_temporaries_are_removed_on_resume(tmp_path):
    out = str(tmp_path / "run")
    old = os.umask(0o027)
    try:
        run_morph(_compose(TINY + ["optim.max_iterations=1"]), out)
        for name in (".tmp-abc123.pt", ".final.npz.x1y2.tmp", ".metrics.json.zz.tmp"):
            open(os.path.join(out, name), "wb").write(b"half a file")
        run_morph(_compose(TINY + ["optim.max_iterations=1", "resume=true"]), out)
        modes = {f: os.stat(os.path.join(out, f)).st_mode & 0o777 for f in os.listdir(out)
                 if os.path.isfile(os.path.join(out, f))}
    finally:
        os.umask(old)
    assert not any(f.endswith(".tmp") or f.startswith(".tmp-") for f in modes), sorted(modes)
    assert set(modes.values()) == {0o640}, modes


# ------------------------------------------------------------------------------------ 10, 11, 12: silent results


@pytest.mark.parametrize("override,key", [("+optim.lrr=1", "optim.lrr"), ("+sim.stepz=5", "sim.stepz")])
def test_keys_added_with_plus_are_refused_before_anything_is_written(tmp_path, override, key):
    """Item 10."""
    for name in ("morph", "simulate"):
        if name == "simulate" and key.startswith("optim"):
            continue
        out = str(tmp_path / name)
        run = run_morph if name == "morph" else run_simulate
        with pytest.raises(ConfigError) as err:
            run(_compose(TINY[:5] + [override], name=name), out)
        _one_line(err.value, f"'{key}'", "'+'")
        assert not os.path.exists(out)


def test_a_run_whose_every_trial_is_non_finite_fails_with_the_stable_dt(tmp_path):
    """Item 11: sim.dt = 1 makes every trial step blow up; the run ends with an error naming the stable step."""
    out = str(tmp_path / "run")
    with pytest.raises(RunFailedError) as err:
        run_morph(_compose(TINY + ["sim.dt=1.0", "optim.max_iterations=1"]), out)
    _one_line(err.value, "non-finite", "sim.dt = 1 s exceeds the stable time step", "sim.dt=null")
    m = _metrics(out)
    assert m["converged"] is False and "non-finite" in m["failed"]
    assert m["stages"][0]["rejected_nonfinite"] > 0


def test_the_cli_exits_non_zero_when_a_run_fails(tmp_path):
    """Item 11 through the console script: a non-zero exit and one line saying why."""
    p = _morph_process(_cli_args(tmp_path, "dt1", ["sim.dt=1.0", "optim.max_iterations=1"]))
    _, err = p.communicate(timeout=600)
    assert p.returncode != 0
    assert "mpmtorch-morph: stage 1: every trial of the optimizer was non-finite" in err
    assert "Traceback" not in err


def _particles(n, E=100.0):
    x = torch.rand(n, 2, dtype=torch.float64) * 0.4 + 0.3
    return Particles.uniform(x, density=1.0, vol_per_particle=1e-3, E=E, nu=0.3)


def test_extreme_values_give_clear_named_errors(tmp_path):
    """Item 12: E < 0 (library) and E <= 0 (app), density 1e-300, N = 0 (rollout, stable_dt, cfl_dt), a misspelled chain_targets key, a
    target outside the domain (not the out_of_domain='clamp' advice), and no 300-digit numbers."""
    sim = Simulator(Grid.square(16), dt=1e-3)
    for E in (-1.0, float("nan"), float("-inf")):  # E = 0 is a stress-free body (the app refuses it, see below)
        with pytest.raises(ValueError) as err:
            sim.rollout(_particles(10, E), 1)
        _one_line(err.value, "Young's modulus E must be finite and >= 0")
    sim.rollout(_particles(10, 0.0), 1)
    with pytest.raises(ValueError) as err:
        sim.rollout(_particles(0), 1)
    _one_line(err.value, "Simulator.rollout", "N = 0")
    with pytest.raises(ValueError) as err:
        sim.stable_dt(_particles(0))
    _one_line(err.value, "Simulator.stable_dt", "N = 0")
    with pytest.raises(ValueError, match=r"cfl_dt.*N = 0"):
        cfl_dt(torch.zeros(0), torch.zeros(0), torch.zeros(0), 0.1)
    cases = [
        (["scene.density=1e-300"], ConfigError, "'scene.density'"),
        (["material.E=0"], ConfigError, "'material.E'"),
        (["material.E=-1"], ConfigError, "'material.E'"),
        (["chain=2", "chain_targets=[{inner_ratioo: 0.3}]"], ConfigError, "'chain_targets[0].inner_ratioo'"),
        (["target.region.center=[0.97,0.5]"], ConfigError, "'target.region'"),
        (["scene.velocity=[1e300,0]"], ConfigError, "'scene.velocity'"),
        (["sim.n_cells=" + "1" * 40], ConfigError, "'sim.n_cells'"),
        (["sim.steps=" + "1" * 40], ConfigError, "'sim.steps'"),
    ]
    for i, (over, kind, needle) in enumerate(cases):
        out = str(tmp_path / f"c{i}")
        keys = {o.split("=")[0] for o in over}
        with pytest.raises(kind) as err:
            run_morph(_compose([t for t in TINY if t.split("=")[0] not in keys] + over), out)
        _one_line(err.value, needle)
        assert "out_of_domain='clamp'" not in str(err.value)
        assert not any(len(w) > 20 and w.strip("0123456789,.") == "" for w in str(err.value).split()), err.value
    from mpmtorch.control.losses import GridMassLoss

    tiny = torch.full((4,), 1e-300, dtype=torch.float64)
    with pytest.raises(ValueError) as err:
        GridMassLoss(torch.full((4, 2), 0.5, dtype=torch.float64), tiny, Grid.square(16), tiny)
    _one_line(err.value, "GridMassLoss", "under/overflow")
