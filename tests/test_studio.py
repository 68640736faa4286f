"""The studio's server side (no browser): form -> validated CLI overrides, the CLI in a subprocess (start, stop,
resume), progress read from the run directory, replayed frames, refused uploads, file lookup that never leaves its
folder, and the playground's gravity well. The browser tests are in test_studio_e2e.py."""

import io
import os
import time

import numpy as np
import pytest
import torch
from PIL import Image

from mpmtorch.control.checkpoint import save_checkpoint
from mpmtorch.pictures.render import DENSITY_COLORS
from mpmtorch.studio import compare, downloads, runs, uploads, views
from mpmtorch.studio import playground as pgmod
from mpmtorch.studio.playground import Playground

# A tiny draft problem: seconds per run on 2 cores.
TINY = {"sim.n_cells": "16", "sim.steps": "20", "control.stride": "10"}
CLI_FILES = ("config_resolved.yaml", "metrics.json", "controls.pt", "checkpoint_stage1.pt", "initial.npz",
             "final.npz", "animation.gif", "metrics_stage1.json")


def form(**kw):
    f = {"run_name": "t", "quality": "draft", "scene": "disk", "target": "ring", "logging": "quiet", **TINY}
    f.update(kw)
    return f


def png(size=(64, 64), disk=True) -> bytes:
    yy, xx = np.mgrid[0:size[1], 0:size[0]]
    a = np.full((size[1], size[0]), 255, np.uint8)
    if disk:
        a[(xx - size[0] / 2) ** 2 + (yy - size[1] / 2) ** 2 < (min(size) / 3) ** 2] = 0
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return buf.getvalue()


# ------------------------------------------------------------------------------------------ overrides


def test_overrides_are_an_argument_list_of_checked_values(tmp_path):
    ov = runs.build_overrides(form(**{"material.E": "250", "overwrite": True}), str(tmp_path))
    assert ov[:2] == [f"output_root={tmp_path}", "run_name=t"]
    assert "quality=draft" in ov and "material.E=250.0" in ov and "sim.n_cells=16" in ov and "overwrite=true" in ov
    argv = runs.argv(ov)
    assert argv[:3] == [os.sys.executable, "-m", "mpmtorch.app.morph"] and argv[3:] == ov
    assert runs.command_line(ov).startswith("mpmtorch-morph output_root=")
    cfg = runs.compose(ov)
    assert cfg.sim.n_cells == 16 and cfg.optim.max_iterations == 5 and cfg.material.E == 250.0


@pytest.mark.parametrize("field,value", [
    ("material.E", "1; rm -rf /"), ("material.E", "$(touch /tmp/x)"), ("material.E", "nan"), ("material.E", "-3"),
    ("sim.n_cells", "16.5"), ("sim.n_cells", "100000"), ("scene", "disk scene.body.image=/etc/passwd"),
    ("target", "../../x"), ("quality", "ultra"), ("run_name", "../escape"), ("run_name", "a/b"), ("run_name", ""),
    ("run_name", "x\ny"), ("hydra.run.dir", "/tmp"),
])
def test_bad_form_values_are_refused_naming_the_field(tmp_path, field, value):
    with pytest.raises(runs.FormError) as e:
        runs.build_overrides(form(**{field: value}), str(tmp_path))
    assert field.split(".")[0] in str(e.value) or "unknown" in str(e.value)


def test_image_group_needs_an_uploaded_file(tmp_path):
    with pytest.raises(runs.FormError, match="upload"):
        runs.build_overrides(form(target="image"), str(tmp_path))
    path = uploads.accept_upload("blob.png", png(), str(tmp_path / "up"))
    ov = runs.build_overrides(form(target="image"), str(tmp_path), {"target": path})
    assert f"target.region.path={path}" in ov
    assert runs.compose(ov).target.region.path == path


def test_compose_reports_the_validators_message(tmp_path):
    with pytest.raises(runs.FormError, match="stride"):
        runs.compose(runs.build_overrides(form(), str(tmp_path)) + ["control.stride=0"])


# ------------------------------------------------------------------------------------------ subprocess


def _wait(proc, timeout=120):
    t0 = time.time()
    while proc.running and time.time() - t0 < timeout:
        time.sleep(0.2)
    assert not proc.running, "the morph subprocess did not finish in time"


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A tiny draft run the CLI finished (one start-up, shared by the tests that only read it)."""
    outputs = tmp_path_factory.mktemp("outputs")
    proc = runs.start(runs.build_overrides(form(), str(outputs)))
    _wait(proc)
    assert proc.returncode == 0, proc.log_tail()
    return proc.directory


def _unfinished_copy(directory, dest):
    """What a run in progress or a stopped run holds: the finished run without the files the CLI writes at the end
    (its checkpoint after the last iteration stays)."""
    import shutil

    shutil.copytree(directory, dest)
    for name in os.listdir(dest):
        if name in ("metrics.json", "controls.pt", "final.npz") or name.startswith(("animation", "metrics_stage")):
            os.remove(os.path.join(dest, name))
    return str(dest)


def test_start_writes_the_cli_run_directory_and_progress(finished_run):
    for name in CLI_FILES:
        assert os.path.isfile(os.path.join(finished_run, name)), name
    prog = runs.read_progress(finished_run)
    assert prog["done"] and prog["iteration"] == 5 and len(prog["losses"]) == 5
    assert prog["metrics"]["iterations"] == 5 and prog["wall_time_s"] > 0
    assert runs.list_runs(os.path.dirname(finished_run)) == ["t"]
    rp = views.replay(finished_run)
    assert rp.source == "controls.pt" and len(rp) >= 2 and rp.steps[-1] == 20
    for mode in views.MODES:
        rgb = rp.frame(len(rp) - 1, mode)
        assert rgb.shape == (views.VIEW_PX, views.VIEW_PX, 3)
    colors = {tuple(c) for c in rp.frame(0, "mass").reshape(-1, 3)}
    assert tuple(DENSITY_COLORS["high"]) in colors and tuple(DENSITY_COLORS["zero"]) in colors


def test_stop_leaves_a_resumable_directory(tmp_path):
    ov = runs.build_overrides(form(quality="balanced"), str(tmp_path))
    proc = runs.start(ov)
    ckpt = os.path.join(proc.directory, "checkpoint_stage1.pt")
    t0 = time.time()
    while not os.path.exists(ckpt) and time.time() - t0 < 120 and proc.running:
        time.sleep(0.1)
    proc.stop()
    assert not proc.running and proc.stopped_by_user
    stopped = runs.read_progress(proc.directory)
    assert not stopped["done"] and 1 <= stopped["iteration"] < 20
    resumed = runs.start(runs.build_overrides(form(quality="balanced", resume=True), str(tmp_path)))
    _wait(resumed)
    assert resumed.returncode == 0, resumed.log_tail()
    prog = runs.read_progress(resumed.directory)
    assert prog["done"] and prog["iteration"] >= stopped["iteration"]
    assert prog["losses"][:stopped["iteration"]] == stopped["losses"]


def test_progress_reads_a_checkpoint(tmp_path):
    hist = [{"iteration": i, "loss": 1.0 / (i + 1)} for i in range(3)]
    save_checkpoint(str(tmp_path / "checkpoint_stage1.pt"), {}, {0: torch.zeros(4, 2, 2)},
                    {"iteration": 3, "history": hist})
    prog = runs.read_progress(str(tmp_path))
    assert prog["losses"] == [1.0, 0.5, 1.0 / 3] and prog["iteration"] == 3 and not prog["done"]
    (tmp_path / "checkpoint_stage2.pt").write_bytes(b"garbage")
    assert runs.read_progress(str(tmp_path))["iteration"] == 3


# ------------------------------------------------------------------------------------------ files


def test_safe_path_never_leaves_its_folder(tmp_path):
    root = tmp_path / "outputs"
    (root / "run").mkdir(parents=True)
    (root / "run" / "metrics.json").write_text("{}")
    (tmp_path / "secret.txt").write_text("no")
    os.symlink(tmp_path / "secret.txt", root / "run" / "link.txt")
    assert runs.safe_path(str(root), "run", "metrics.json") == str(root / "run" / "metrics.json")
    for parts in [("..", "secret.txt"), ("run", "..", "..", "secret.txt"), ("/etc/passwd",), ("run", "link.txt"),
                  ("run",), ("run", "missing"), ("run\x00", "metrics.json"), ("",)]:
        assert runs.safe_path(str(root), *parts) is None, parts


# ------------------------------------------------------------------------------------------ uploads


@pytest.mark.parametrize("name,data,why", [
    ("empty.png", b"", "empty"),
    ("notes.png", b"this is not a picture at all", "not an image"),
    ("tiny.png", None, "too small"),
    ("huge.png", "huge", "limit"),
    ("blank.png", "blank", "empty"),
], ids=lambda v: v if isinstance(v, str) else None)  # the test ids name the files, never their bytes
def test_bad_uploads_are_refused_with_a_message(tmp_path, name, data, why):
    if data is None:
        data = png((1, 1), disk=False)
    elif data == "blank":
        data = png(disk=False)
    elif data == "huge":  # made here, not at collection: 50 MiB held for the session and printed in its test id
        data = b"\x89PNG" + b"\0" * (50 * 2**20)
    with pytest.raises(ValueError, match=why):
        uploads.accept_upload(name, data, str(tmp_path))
    assert [f for f in os.listdir(tmp_path)] == []


@pytest.mark.parametrize("name", [b"\xff\xfe\x00bad.png", "caf\udce9.png", "../../etc/passwd", "a" * 500 + ".png"])
def test_upload_names_are_never_paths(tmp_path, name):
    path = uploads.accept_upload(name, png(), str(tmp_path))
    assert os.path.dirname(path) == str(tmp_path) and path.endswith(".png")
    shown = uploads.display_name(name)
    assert shown.isprintable() and len(shown) <= uploads.MAX_NAME_CHARS + 3
    shown.encode("utf-8")


# ------------------------------------------------------------------------------------------ playground


def test_playground_scene_and_well():
    pg = Playground()
    assert 4500 <= pg.n <= 5500
    assert set(pg.particles.material.tolist()) == {0, 1, 2}
    assert pg.stable_dt() > 0
    pg.set_params(gravity=0.0)
    c0 = np.array(pg.center_of_mass())
    target = np.array([0.15, 0.85])
    pg.well = tuple(target)
    for _ in range(20):
        pg.advance()
    c1 = np.array(pg.center_of_mass())
    assert np.linalg.norm(target - c1) < np.linalg.norm(target - c0) - 0.02
    f = pg.frame()
    assert len(f["xy"]) == 4 * pg.n and len(f["color"]) == pg.n
    assert all(np.isfinite(pg.energy_density().numpy()))


def test_playground_parameters_and_materials():
    pg = Playground()
    with pytest.raises(ValueError):
        pg.set_params(E=-1.0)
    with pytest.raises(ValueError):
        pg.set_params(dt=float("nan"))
    with pytest.raises(ValueError):
        pg.set_params(code="__import__('os')")
    pg.set_params(E=1000.0, nu=0.3, dt=1e-4, substeps=3)
    assert float(pg.particles.E[0]) == 1000.0 and pg.sim.dt == 1e-4
    pg.set_material(0, "fluid")
    assert pg.body_kind[0] == "fluid" and bool((pg.particles.material[pg.owner == 0] == 2).all())
    with pytest.raises(ValueError):
        pg.set_material(5, "fluid")
    pg.advance()
    assert pg.steps == 3
    pg.reset()
    assert pg.steps == 0 and pg.body_kind == ["elastic", "snow", "fluid"]


def test_playground_reset_restores_the_default_scene():
    pg = Playground()
    n0 = pg.n
    pg.add_body("fluid", pgmod.drop_shape("disk", (0.5, 0.9)))
    pg.set_material(3, "snow")
    pg.advance()
    pg.reset()
    assert pg.n == n0 and pg.body_kind == ["elastic", "snow", "fluid"] and pg.steps == 0
    assert pg.owner.max().item() == len(pgmod.BODIES) - 1 and pg.state.x.shape[0] == n0


# ------------------------------------------------------------------------------------------ drawn and dropped bodies


def test_a_drawn_stroke_joins_the_simulation_and_moves():
    pg = Playground()
    n0 = pg.n
    stroke = [(0.2 + 0.01 * i, 0.9) for i in range(31)]  # along the top, above every default body
    added = pg.add_body("snow", pgmod.stroke_shape(stroke, 0.03))
    assert added > 50 and pg.n == n0 + added and pg.state.x.shape[0] == pg.n and pg.body.mu_full.shape[0] == pg.n
    assert pg.body_kind[-1] == "snow" and int((pg.owner == 3).sum()) == added
    assert bool((pg.particles.material[n0:] == pgmod.MATERIALS.index("snow")).all())
    new = pg.state.x[n0:].clone()
    # Inside the brush: every new particle within the radius (plus half a lattice spacing) of the stroke's segment.
    assert float(new[:, 0].min()) >= 0.2 - 0.03 - 0.01 and float(new[:, 0].max()) <= 0.5 + 0.03 + 0.01
    assert float((new[:, 1] - 0.9).abs().max()) <= 0.03 + 1e-6
    assert float(pg.state.v[n0:].abs().max()) == 0.0  # at rest
    for _ in range(30):  # 0.06 s: a free fall of g t^2 / 2 = 0.036
        pg.advance()
    moved = pg.state.x[n0:]
    assert float(moved[:, 1].mean()) < float(new[:, 1].mean()) - 0.02  # falling under gravity
    f = pg.frame()
    assert len(f["xy"]) == 4 * pg.n and len(f["color"]) == pg.n
    assert np.isfinite(pg.energy_density().numpy()).all()


def test_a_dropped_shape_lands_at_the_click_point():
    pg = Playground()
    n0 = pg.n
    added = pg.add_body("elastic", pgmod.drop_shape("star", (0.5, 0.88)))
    c = pg.state.x[n0:].mean(0)
    assert added > 20 and abs(float(c[0]) - 0.5) < 0.02 and abs(float(c[1]) - 0.88) < 0.03
    for name in pgmod.DROP_SHAPES:
        assert pgmod.drop_shape(name, (0.5, 0.5)).bbox[2] - pgmod.drop_shape(name, (0.5, 0.5)).bbox[0] <= \
            pgmod.DROP_SIZE + 1e-9


def test_new_bodies_keep_to_the_box_the_budget_and_free_space():
    pg = Playground()
    n0 = pg.n
    lo, hi = pg.interior()
    # Outside the box, and inside the wall band only: refused, naming the box.
    for shape in (pgmod.drop_shape("disk", (1.6, 0.5)), pgmod.stroke_shape([(0.02, 0.3), (0.02, 0.7)], 0.015)):
        with pytest.raises(pgmod.BodyRefused, match="outside the box"):
            pg.add_body("fluid", shape)
    for at in ((0.5, 0.01), (0.99, 0.5), (float("nan"), 0.5)):
        with pytest.raises(pgmod.BodyRefused, match="outside the box|not finite"):
            pg.drop_body("snow", "disk", at)
    assert pg.n == n0
    # Half over the wall: only the particles inside the interior are added.
    pg.add_body("fluid", pgmod.drop_shape("square", (0.03, 0.9)))
    assert float(pg.state.x[n0:].min()) >= lo and float(pg.state.x[n0:].max()) <= hi
    # Entirely over a body already there: refused.
    with pytest.raises(pgmod.BodyRefused, match="over the bodies"):
        pg.add_body("fluid", pgmod.stroke_shape([(0.24, 0.62)], 0.03))
    # The budget: drop disks across the free top of the box (a fresh row each time) until one is refused.
    refused = None
    for k in range(200):
        try:
            pg.add_body("fluid", pgmod.drop_shape("square", (0.1 + 0.17 * (k % 5), 0.1 + 0.17 * ((k // 5) % 5))))
        except pgmod.BodyRefused as exc:
            if "budget" in str(exc):
                refused = str(exc)
                break
        pg.advance(2)  # the scene moves between drops, freeing space
    assert refused is not None and f"{pgmod.PARTICLE_BUDGET:,}" in refused
    assert pg.n <= pgmod.PARTICLE_BUDGET
    pg.advance()  # the simulation goes on after every refusal
    assert np.isfinite(pg.state.x.numpy()).all()


@pytest.mark.parametrize("make", [
    lambda: pgmod.stroke_shape([(float("nan"), 0.5)], 0.03),
    lambda: pgmod.stroke_shape([("0.5; import os", 0.5)], 0.03),
    lambda: pgmod.stroke_shape([], 0.03),
    lambda: pgmod.stroke_shape([(0.5, 0.5)], 5.0),
    lambda: pgmod.drop_shape("__import__('os')", (0.5, 0.5)),
    lambda: pgmod.drop_shape("disk", (float("inf"), 0.5)),
])
def test_bad_bodies_from_the_browser_are_refused(make):
    with pytest.raises(pgmod.BodyRefused):
        make()


def test_bodies_added_while_the_frame_loop_runs():
    """The page adds bodies from its event loop while a thread advances the scene: the lock keeps them consistent."""
    import threading

    pg = Playground()
    stop, errors = threading.Event(), []

    def run():
        try:
            while not stop.is_set():
                pg.advance(2)
                f = pg.frame()
                assert len(f["xy"]) == 4 * len(f["color"])
        except Exception as exc:  # reported below
            errors.append(exc)

    t = threading.Thread(target=run)
    t.start()
    try:
        for i in range(6):
            pg.add_body(pgmod.MATERIALS[i % 3], pgmod.drop_shape("disk", (0.15 + 0.14 * i, 0.9)))
    finally:
        stop.set()
        t.join()
    assert errors == [] and pg.state.x.shape[0] == pg.n == pg.owner.shape[0] == pg.body.mu_full.shape[0]
    with pytest.raises(pgmod.BodyRefused, match="material"):
        pg.add_body("lava", pgmod.drop_shape("disk", (0.5, 0.5)))


# ------------------------------------------------------------------------------------------ downloads


def _check_downloads(directory, n_frames_expected=None):
    import zipfile

    import imageio_ffmpeg

    from mpmtorch.shapes.pointcloud_io import load_particles

    rp = views.replay(directory)
    n = len(rp)
    if n_frames_expected is not None:
        assert n == n_frames_expected
    name, gif = downloads.make("gif", rp, "r", "mass", True, rp.fps)
    assert name == "r_mass.gif" and gif[:6] in (b"GIF89a", b"GIF87a")
    assert Image.open(io.BytesIO(gif)).n_frames == n
    name, mp4 = downloads.make("mp4", rp, "r", "points", False, rp.fps)
    assert name == "r_points_no_target.mp4" and b"ftyp" in mp4[:16]
    path = os.path.join(directory, "..", "read_back.mp4")
    with open(path, "wb") as f:
        f.write(mp4)
    reader = imageio_ffmpeg.read_frames(path)
    meta = next(reader)
    frames = [np.frombuffer(b, np.uint8) for b in reader]
    assert tuple(meta["size"]) == (views.VIEW_PX, views.VIEW_PX) and len(frames) == n
    first = frames[0].reshape(views.VIEW_PX, views.VIEW_PX, 3)
    assert (first < 128).any() and (first > 200).any()  # dots on white, not a blank video
    name, zf = downloads.make("frames", rp, "r", "mass", True)
    with zipfile.ZipFile(io.BytesIO(zf)) as z:
        names = z.namelist()
        assert len(names) == n and names[0] == "frame_0000_step_00000.png"
        last = np.asarray(Image.open(io.BytesIO(z.read(names[-1]))).convert("RGB"))
    assert last.shape == (views.VIEW_PX, views.VIEW_PX, 3)
    assert {tuple(c) for c in last.reshape(-1, 3)} <= {tuple(c) for c in DENSITY_COLORS.values()} | {(0, 0, 0)}
    name, zp = downloads.make("points", rp, "r")
    with zipfile.ZipFile(io.BytesIO(zp)) as z:
        assert sorted(z.namelist()) == ["final.npz", "frames.npz", "initial.npz"]
        out = os.path.join(directory, "..", "points_" + os.path.basename(directory))
        z.extractall(out)
    init, final = load_particles(os.path.join(out, "initial.npz")), load_particles(os.path.join(out, "final.npz"))
    assert torch.equal(init.particles.x, rp.scene.particles.x.to(init.particles.x.dtype))
    assert torch.equal(final.particles.x, rp.final.x.to(final.particles.x.dtype))
    fr = np.load(os.path.join(out, "frames.npz"))
    assert list(fr["steps"]) == rp.steps and fr["x"].shape == (n, rp.scene.particles.n, 2)
    with pytest.raises(ValueError, match="kind"):
        downloads.make("../../etc/passwd", rp, "r")
    return rp, final


def test_every_download_of_a_finished_run(finished_run):
    from mpmtorch.shapes.pointcloud_io import load_particles

    rp, final = _check_downloads(finished_run)
    assert rp.source == "controls.pt"
    # The replayed final state is the CLI's own final.npz: same simulator, same controls.
    cli = load_particles(os.path.join(finished_run, "final.npz"))
    assert torch.allclose(final.particles.x.double(), cli.particles.x.double(), atol=1e-6)


def test_every_download_of_a_run_in_progress_or_stopped(finished_run, tmp_path):
    d = _unfinished_copy(finished_run, tmp_path / "t")
    rp, _ = _check_downloads(d)
    assert rp.source == "checkpoint_stage1.pt"


# ------------------------------------------------------------------------------------------ compare


def test_compare_rows_of_a_finished_and_an_unfinished_run(finished_run, tmp_path):
    import json
    import shutil

    outputs = tmp_path / "outputs"
    outputs.mkdir()
    shutil.copytree(finished_run, outputs / "done")
    _unfinished_copy(finished_run, outputs / "going")
    done, going = compare.run_directory(str(outputs), "done"), compare.run_directory(str(outputs), "going")
    assert done == str(outputs / "done") and going == str(outputs / "going")
    with open(os.path.join(done, "metrics.json")) as f:
        m = json.load(f)
    a, b = compare.summary(done), compare.summary(going)
    assert a["status"] == "finished" and a["loss"] == m["loss"] and a["iou"] == m["iou"]
    assert a["ejected_mass_fraction"] == m["ejected_mass_fraction"] and a["iterations"] == m["iterations"] == 5
    assert a["wall_time_s"] == m["wall_time_s"] and a["initial_loss"] == m["initial_loss"]
    prog = runs.read_progress(going)
    assert b["status"].startswith("unfinished") and b["iterations"] == prog["iteration"] == 5
    assert b["loss"] == prog["losses"][-1] and b["iou"] is None and b["wall_time_s"] == prog["wall_time_s"]
    rows = compare.table_rows([a, b])
    assert [r["run"] for r in rows] == ["done", "going"] and rows[1]["iou"] == "–"
    assert rows[0]["iou"] == f"{m['iou']:.3f}" and rows[0]["iterations"] == "5"
    assert set(rows[0]) == {k for k, _ in compare.COLUMNS}


@pytest.mark.parametrize("name", ["..", ".", "", None, "../outputs", "done/..", "/etc", "nowhere", "plain"])
def test_compare_names_never_leave_the_outputs_folder(tmp_path, name):
    outputs = tmp_path / "outputs"
    (outputs / "done").mkdir(parents=True)
    (outputs / "done" / "config_resolved.yaml").write_text("x: 1\n")
    (outputs / "plain").mkdir()  # a folder that is not a run
    (tmp_path / "config_resolved.yaml").write_text("x: 1\n")
    assert compare.run_directory(str(outputs), name) is None
    assert compare.run_directory(str(outputs), "done") == str(outputs / "done")


def test_replays_align_on_simulated_time():
    fast = views.Replay(None, [0, 5, 10], [None] * 3, [None] * 3, "x", dt=0.1)
    slow = views.Replay(None, [0, 2, 4, 6, 8], [None] * 5, [None] * 5, "x", dt=0.05)
    assert fast.duration == pytest.approx(1.0) and slow.duration == pytest.approx(0.4)
    assert compare.shared_duration([fast, slow]) == pytest.approx(1.0)
    assert [fast.index_at(t) for t in (0.0, 0.49, 0.5, 0.99, 1.0, 5.0)] == [0, 0, 1, 1, 2, 2]
    assert [slow.index_at(t) for t in (0.0, 0.1, 0.19, 0.4, 1.0)] == [0, 1, 1, 4, 4]


# ------------------------------------------------------------------------------------------ a crashed run


def test_a_killed_run_leaves_a_directory_the_studio_reads_and_resumes(tmp_path):
    """SIGKILL (a crash, no chance to clean up) mid-run: the page can still replay, download, compare and resume it."""
    ov = runs.build_overrides(form(quality="balanced", **{"optim.tol": "0"}), str(tmp_path))
    proc = runs.start(ov)
    ckpt = os.path.join(proc.directory, "checkpoint_stage1.pt")
    t0 = time.time()
    while not os.path.exists(ckpt) and time.time() - t0 < 120 and proc.running:
        time.sleep(0.1)
    proc.proc.kill()
    proc.proc.wait()
    assert proc.returncode == -9 and not proc.stopped_by_user
    killed = runs.read_progress(proc.directory)
    assert not killed["done"] and killed["iteration"] >= 1
    assert compare.summary(proc.directory)["status"].startswith("unfinished")
    _check_downloads(proc.directory)
    resumed = runs.start(runs.build_overrides(form(quality="balanced", resume=True, **{"optim.tol": "0"}),
                                              str(tmp_path)))
    _wait(resumed)
    assert resumed.returncode == 0, resumed.log_tail()
    prog = runs.read_progress(resumed.directory)
    assert prog["done"] and prog["losses"][:killed["iteration"]] == killed["losses"]


def test_a_bad_upload_with_a_non_utf8_name_is_refused_with_a_printable_message(tmp_path):
    for name in (b"\xff\xfe\x00bad.png", "caf\udce9.png"):
        with pytest.raises(ValueError) as e:
            uploads.accept_upload(name, b"not a picture", str(tmp_path))
        msg = str(e.value)
        assert msg.isprintable() and "not an image" in msg
        msg.encode("utf-8")
    assert os.listdir(tmp_path) == []
