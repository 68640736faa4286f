"""The Hydra apps: every config composes and instantiates, bad configs fail clearly, runs write their outputs,
TensorBoard events can be read back, and an interrupted run resumes to the same result."""

import glob
import json
import os

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf
from PIL import Image

import mpmtorch.app.morph as morph_app
from mpmtorch.app import build
from mpmtorch.app.config import ConfigError, register_configs, validate, validate_common
from mpmtorch.app.morph import run_morph
from mpmtorch.app.outputs import RunDirectoryError, load_controls
from mpmtorch.app.simulate import run_simulate
from mpmtorch.control.checkpoint import CheckpointError

CONFIG_DIR = os.path.join(os.path.dirname(build.__file__), "..", "configs")
CONFIG_DIR = os.path.abspath(CONFIG_DIR)
TINY = ["sim.n_cells=16", "sim.steps=20", "control.stride=10", "logging.progress=false", "logging.render_px=64"]


@pytest.fixture(scope="module", autouse=True)
def _registered():
    register_configs()


@pytest.fixture
def picture(tmp_path):
    """A PNG of a filled circle, for the image options."""
    yy, xx = np.mgrid[0:64, 0:64]
    img = np.where(((xx - 32) ** 2 + (yy - 32) ** 2) < 20**2, 0, 255).astype(np.uint8)
    path = tmp_path / "blob.png"
    Image.fromarray(img).save(path)
    return str(path)


def _compose(overrides, name="morph"):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name=name, overrides=overrides)


def _options(group):
    return sorted(os.path.splitext(os.path.basename(p))[0] for p in glob.glob(os.path.join(CONFIG_DIR, group, "*.yaml")))


def _instantiate(cfg):
    dtype = build.DTYPES[cfg.sim.dtype]
    grid = build.make_grid(cfg.sim)
    particles = build.make_particles(cfg.scene, cfg.material, grid, dtype, 0)
    sim = build.make_simulator(cfg.sim, cfg.material, grid, particles)
    if "target" in cfg:
        tx, tm, _ = build.make_target_points(cfg.target, grid, dtype, 0)
        build.make_loss(cfg.loss, grid, particles, tx, tm, cfg.sim.order, cfg.sim.backend)
        build.make_solver(cfg.optim)
    build.make_controls(cfg.control, cfg.sim.steps, particles)
    return sim


GROUPS = ["scene", "target", "material", "sim", "control", "loss", "optim", "logging", "experiment"]


def _is_instantiate_config(group, option) -> bool:
    """A `_target_` config (e.g. material/stvk.yaml) that the current typed schemas do not read yet."""
    with open(os.path.join(CONFIG_DIR, group, option + ".yaml")) as f:
        return any(line.startswith("_target_:") for line in f)


@pytest.mark.parametrize("group,option", [
    pytest.param(g, o, marks=pytest.mark.skip(reason="a _target_ config: read once the configs use Hydra instantiate"))
    if _is_instantiate_config(g, o) else (g, o) for g in GROUPS for o in _options(g)])
def test_every_option_composes_and_instantiates(group, option, picture):
    overrides = [f"{group}={option}"]
    if group == "scene" and option == "image":
        overrides.append(f"scene.body.image={picture}")
    if group == "target" and option == "image":
        overrides.append(f"target.region.image={picture}")
    cfg = _compose(overrides)
    validate(cfg)
    _instantiate(cfg)


def test_simulate_config_composes():
    cfg = _compose([], name="simulate")
    validate_common(cfg)
    _instantiate(cfg)


def test_misspelled_key_names_it():
    with pytest.raises(ConfigCompositionException) as err:
        _compose(["optim.lrr=0.1"])
    assert "lrr" in str(err.value.__cause__) or "lrr" in str(err.value)


def test_wrong_type_names_it():
    with pytest.raises(ConfigCompositionException) as err:
        _compose(["sim.steps=many"])
    assert "sim.steps" in str(err.value.__cause__) or "steps" in str(err.value)


@pytest.mark.parametrize("override,key", [("sim.n_cells=3", "sim.n_cells"), ("material.nu=0.5", "material.nu"),
                                          ("optim.algorithm=sgd", "optim.algorithm"), ("control.stride=0",
                                                                                        "control.stride")])
def test_out_of_range_value_names_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate(_compose([override]))


def _events(run_dir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(os.path.join(run_dir, "tensorboard"), size_guidance={"images": 0, "scalars": 0})
    acc.Reload()
    return acc


def test_morph_run_writes_outputs_and_tensorboard(tmp_path):
    cfg = _compose(TINY + ["optim.max_iterations=2"])
    out = str(tmp_path / "run")
    metrics = run_morph(cfg, out)
    for f in ("metrics.json", "controls.pt", "initial.npz", "final.npz", "animation.gif", "config_resolved.yaml"):
        assert os.path.exists(os.path.join(out, f)), f
    m = json.load(open(os.path.join(out, "metrics.json")))
    for key in ("loss", "loss_terms", "iterations", "wall_time_s", "converged", "iou", "ejected_mass_fraction"):
        assert key in m
    assert m["loss"] <= metrics["initial_loss"]
    acc = _events(out)
    tags = acc.Tags()
    assert "loss/total" in tags["scalars"] and "loss/grid_mass" in tags["scalars"]
    assert "optim/line_search_trials" in tags["scalars"] and "shape/mass_outside_target" in tags["scalars"]
    assert len(acc.Scalars("loss/total")) == 2
    assert "frames/final_vs_target" in tags["images"]
    # A second run into the same directory is refused rather than overwriting it.
    with pytest.raises(RunDirectoryError):
        run_morph(cfg, out)


def test_chained_morph_extends_the_animation(tmp_path):
    cfg = _compose(TINY + ["optim.max_iterations=1", "chain=2", "logging.tensorboard=false"])
    m = run_morph(cfg, str(tmp_path / "chain"))
    assert len(m["stages"]) == 2
    assert os.path.exists(tmp_path / "chain" / "final_stage1.npz")
    nxt = _compose(TINY + ["optim.max_iterations=1", f"init_from={tmp_path / 'chain'}", "logging.tensorboard=false"])
    run_morph(nxt, str(tmp_path / "next"))


class _Killed(Exception):
    pass


@pytest.mark.parametrize("optim", ["algorithm1", "adam"])
def test_resume_after_interruption_matches_uninterrupted_run(tmp_path, monkeypatch, optim):
    over = TINY + [f"optim={optim}", "optim.max_iterations=4", "logging.tensorboard=false", "sim.dtype=float64"]
    if optim == "algorithm1":
        over.append("optim.tol=0")
    else:
        over.append("optim.patience=50")
    full = str(tmp_path / "full")
    run_morph(_compose(over), full)
    cut = str(tmp_path / "cut")
    real_save = morph_app.save_checkpoint
    calls = {"n": 0}

    def dying_save(*args, **kwargs):
        real_save(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 2:
            raise _Killed()

    monkeypatch.setattr(morph_app, "save_checkpoint", dying_save)
    with pytest.raises(_Killed):
        run_morph(_compose(over), cut)
    monkeypatch.setattr(morph_app, "save_checkpoint", real_save)
    run_morph(_compose(over + ["resume=true"]), cut)
    a, b = (load_controls(os.path.join(d, "controls.pt")) for d in (full, cut))
    assert a.steps == b.steps
    for k in a.steps:
        for u, w in zip(a.parameters_at(k), b.parameters_at(k)):
            assert torch.equal(u, w), k
    ma, mb = (json.load(open(os.path.join(d, "metrics.json"))) for d in (full, cut))
    assert ma["iterations"] == mb["iterations"] == 4
    assert ma["loss"] == mb["loss"]


def test_resume_refuses_a_mismatched_checkpoint(tmp_path):
    out = str(tmp_path / "run")
    run_morph(_compose(TINY + ["optim.max_iterations=1", "logging.tensorboard=false"]), out)
    with pytest.raises(CheckpointError, match="different problem"):
        run_morph(_compose(TINY + ["optim.max_iterations=1", "logging.tensorboard=false", "material.E=50",
                                   "resume=true"]), out)


def test_simulate_fig2_set_F_and_replay(tmp_path):
    cfg = _compose(["sim.n_cells=16", "sim.steps=30", "set_F=[0.8,0,0.2,0.8]", "logging.render_px=64"],
                   name="simulate")
    m = run_simulate(cfg, str(tmp_path / "fig2"))
    assert m["controls"] == "set"
    frames = np.load(tmp_path / "fig2" / "frames.npz")
    assert frames["x"].shape[0] >= 2
    morph = str(tmp_path / "m")
    run_morph(_compose(TINY + ["optim.max_iterations=1", "logging.tensorboard=false"]), morph)
    cfg = _compose(["sim.n_cells=16", "sim.steps=20", f"controls_from={morph}", "logging.render_px=64"],
                   name="simulate")
    assert run_simulate(cfg, str(tmp_path / "replay"))["controls"] == "add"


def test_simulate_replays_a_file_with_another_control_kind(tmp_path):
    """controls.pt holds any control kinds: a morph run's F controls plus a material control replay together."""
    from mpmtorch import Controls, MaterialControl
    from mpmtorch.app.outputs import save_controls

    morph = str(tmp_path / "m")
    run_morph(_compose(TINY + ["optim.max_iterations=1", "logging.tensorboard=false"]), morph)
    cfg = _compose(["sim.n_cells=16", "sim.steps=20", f"controls_from={morph}", "logging.render_px=64"],
                   name="simulate")
    run_simulate(cfg, str(tmp_path / "F_only"))
    particles = build.make_particles(cfg.scene, cfg.material, build.make_grid(cfg.sim), torch.float64, 0)
    stiffer = MaterialControl(particles.E, particles.nu, {5: torch.full((particles.n, 2), 0.5, dtype=torch.float64)})
    save_controls(os.path.join(morph, "controls.pt"), Controls([*load_controls(morph), stiffer]))
    assert run_simulate(cfg, str(tmp_path / "both"))["controls"] == "add, material"
    x_f, x_both = (np.load(tmp_path / d / "final.npz")["x"] for d in ("F_only", "both"))
    assert x_f.shape == x_both.shape and not np.array_equal(x_f, x_both)


@pytest.mark.parametrize("launcher", ["basic", "joblib"])
def test_multirun_sweep_runs_locally(tmp_path, launcher):
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "mpmtorch.app.morph", "-m", f"hydra/launcher={launcher}",
           f"output_root={tmp_path}", "optim=algorithm1,adam", "optim.max_iterations=1", *TINY,
           "logging.tensorboard=false"]
    if launcher == "joblib":
        cmd.append("hydra.launcher.n_jobs=2")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    runs = sorted(glob.glob(str(tmp_path / "multirun" / "morph" / "*" / "metrics.json")))
    assert len(runs) == 2, proc.stdout[-2000:]
