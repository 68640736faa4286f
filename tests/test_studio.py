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
from mpmtorch.studio import runs, uploads, views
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


def test_start_writes_the_cli_run_directory_and_progress(tmp_path):
    ov = runs.build_overrides(form(), str(tmp_path))
    proc = runs.start(ov)
    _wait(proc)
    assert proc.returncode == 0, proc.log_tail()
    for name in CLI_FILES:
        assert os.path.isfile(os.path.join(proc.directory, name)), name
    prog = runs.read_progress(proc.directory)
    assert prog["done"] and prog["iteration"] == 5 and len(prog["losses"]) == 5
    assert prog["metrics"]["iterations"] == 5
    assert runs.list_runs(str(tmp_path)) == ["t"]
    rp = views.replay(proc.directory)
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
    ("huge.png", b"\x89PNG" + b"\0" * (50 * 2**20), "limit"),
    ("blank.png", "blank", "empty"),
])
def test_bad_uploads_are_refused_with_a_message(tmp_path, name, data, why):
    if data is None:
        data = png((1, 1), disk=False)
    elif data == "blank":
        data = png(disk=False)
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
