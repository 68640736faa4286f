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
from hydra.utils import get_object
from omegaconf import OmegaConf
from PIL import Image

import mpmtorch.app.morph as morph_app
from mpmtorch.app import build, registry
from mpmtorch.app.config import (BODY_SCHEMAS, MATERIAL_SCHEMAS, SOLVER_SCHEMAS, ConfigError, register_configs,
                                 validate, validate_common)
from mpmtorch.shapes.pointcloud_io import save_particles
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


@pytest.fixture
def cloud_file(tmp_path):
    """A 3D point cloud (xyz text): the lattice points of a ball, for shape=cloud."""
    g = np.stack(np.meshgrid(*[np.linspace(-1, 1, 15)] * 3, indexing="ij"), -1).reshape(-1, 3)
    path = tmp_path / "ball.xyz"
    np.savetxt(path, g[(g ** 2).sum(1) <= 1.0])
    return str(path)


@pytest.fixture
def particle_file(tmp_path):
    """An npz particle set, for shape=file."""
    from mpmtorch.shapes import primitives as shp

    path = tmp_path / "body.npz"
    save_particles(str(path), shp.sample_particles(shp.disk((0.5, 0.5), 0.3), 1 / 16, ppc=2))
    return str(path)


def _compose(overrides, name="morph"):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name=name, overrides=overrides)


def _options(group):
    return sorted(os.path.splitext(os.path.basename(p))[0] for p in glob.glob(os.path.join(CONFIG_DIR, group, "*.yaml")))


def _instantiate(cfg):
    """Build every object of ``cfg`` and check each is what its option's ``_target_`` names."""
    dtype = build.DTYPES[cfg.sim.dtype]
    grid = build.make_grid(cfg.sim)
    particles = build.make_particles(cfg.scene, cfg.material, grid, dtype, 0)
    sim = build.make_simulator(cfg.sim, cfg.material, grid, particles)
    assert isinstance(build.make_material(cfg.material), get_object(cfg.material._target_))
    if cfg.scene.body.shape != "file":
        assert build.make_shape(cfg.scene.body).contains(particles.x).all()
    if "target" in cfg:
        tx, tm, _ = build.make_target_points(cfg.target, grid, dtype, 0, body=particles)
        loss = build.make_loss(cfg.loss, grid, particles, tx, tm, cfg.sim.order, cfg.sim.backend,
                               controls=build.make_control_set(cfg, cfg.sim.steps, particles),
                               target_color=build.make_target_colors(cfg.target, tx))
        for name in cfg.loss:
            term = loss.term(name)
            if cfg.loss[name].weight > 0:
                assert isinstance(term, get_object(cfg.loss[name]._target_)), name
            else:
                assert term is None, name
        assert isinstance(build.make_solver(cfg.optim), get_object(cfg.optim._target_))
    controls = build.make_controls(cfg.control, cfg.sim.steps, particles)
    assert controls.mode == cfg.control.mode
    assert controls.steps == list(range(0, cfg.sim.steps, cfg.control.stride))
    return sim


GROUPS = ["scene", "target", "material", "sim", "control", "loss", "optim", "logging", "experiment"]


SOLID_OPTIONS = set(registry.SOLIDS)
SIM_3D = {o for o in _options("sim") if OmegaConf.load(os.path.join(CONFIG_DIR, "sim", f"{o}.yaml")).get("dim") == 3}


def _shape_of(group, option):
    """The shape option a scene / target file picks (its `/shape@...` default)."""
    defaults = OmegaConf.to_container(OmegaConf.load(os.path.join(CONFIG_DIR, group, f"{option}.yaml"))).get(
        "defaults", [])
    return next((v for d in defaults if isinstance(d, dict) for k, v in d.items() if k.startswith("/shape@")), None)


def _group_overrides(group, option, picture, particle_file, cloud_file=None):
    overrides = [f"{group}={option}"]
    # A 3D option needs a 3D simulation, body and target around it (a 2D default would be refused: test_app3d.py).
    if (group in ("scene", "target") and _shape_of(group, option) in SOLID_OPTIONS) or \
            (group == "sim" and option in SIM_3D):
        overrides += [o for o in ("sim=small3d", "scene=sphere", "target=torus")
                      if o.split("=")[0] != group and not (group == "sim" and o.startswith("sim="))]
    if option == "cloud" and group in ("scene", "target"):
        overrides.append(f"{'scene.body' if group == 'scene' else 'target.region'}.path={cloud_file}")
    if group == "scene" and option == "image":
        overrides.append(f"scene.body.path={picture}")
    if group == "target" and option == "image":
        overrides.append(f"target.region.path={picture}")
    if group == "scene" and option == "file":
        overrides.append(f"scene.body.path={particle_file}")
    if group == "loss" and option == "position":
        overrides.append("target=scaled_body")
    return overrides


@pytest.mark.parametrize("group,option", [(g, o) for g in GROUPS for o in _options(g)])
def test_every_option_composes_and_instantiates(group, option, picture, particle_file, cloud_file):
    cfg = _compose(_group_overrides(group, option, picture, particle_file, cloud_file))
    validate(cfg)
    _instantiate(cfg)


@pytest.mark.parametrize("package", ["scene.body", "target.region"])
@pytest.mark.parametrize("option", _options("shape"))
def test_every_shape_composes_and_instantiates_as_body_and_target(option, package, picture, particle_file,
                                                                 cloud_file):
    if package == "target.region" and option == "file":
        with pytest.raises((ConfigCompositionException, ConfigError)):  # a particle set is no target region
            validate(_compose(["target=disk", f"shape@{package}=file", f"{package}.path={particle_file}"]))
        return
    if option in SOLID_OPTIONS:
        # From the 3D options that set no knobs beyond their shape's (scene=box, target=box).
        overrides = ["sim=small3d", "scene=box", "target=box", f"shape@{package}={option}"]
        if option == "cloud":
            overrides.append(f"{package}.path={cloud_file}")
        cfg = _compose(overrides)
        validate(cfg)
        assert OmegaConf.select(cfg, package).shape == option
        _instantiate(cfg)
        return
    # From options that set only the keys every shape has (center, size): another shape's knobs would not fit.
    overrides = ["scene=file" if option == "file" else "scene=disk", "target=disk", f"shape@{package}={option}"]
    if option in ("image", "file"):
        overrides.append(f"{package}.path={picture if option == 'image' else particle_file}")
    if option == "text":
        overrides.append(f"{package}.size=[0.9,0.4]")
    cfg = _compose(overrides)
    validate(cfg)
    assert OmegaConf.select(cfg, package).shape == option
    _instantiate(cfg)


def test_every_kind_of_the_library_has_a_schema_and_an_option():
    """The kinds come from the library (registry); each has its schema and its option file naming its _target_."""
    def targets(group):
        return {o: OmegaConf.load(os.path.join(CONFIG_DIR, group, f"{o}.yaml")).get("_target_")
                for o in _options(group)}

    assert set(MATERIAL_SCHEMAS) == set(registry.materials()) == set(_options("material"))
    for name, cls in registry.materials().items():
        assert get_object(targets("material")[name]) is cls
    shapes = {**registry.SHAPES, **registry.SOLIDS, **registry.PARTICLE_SETS}
    assert set(BODY_SCHEMAS) == set(shapes) == set(_options("shape"))
    for name, factory in shapes.items():
        assert get_object(targets("shape")[name]) is factory
    assert set(SOLVER_SCHEMAS) == set(registry.solvers()) == set(_options("optim"))
    for name, cls in registry.solvers().items():
        assert get_object(targets("optim")[name]) is cls
    assert {OmegaConf.load(os.path.join(CONFIG_DIR, "control", f"{o}.yaml")).mode for o in _options("control")} == \
        set(registry.CONTROL_MODES)
    for o in _options("control"):
        assert targets("control")[o] == registry.F_CONTROL_TARGET
    assert set(registry.loss_terms()) >= {"grid_mass", "position", "velocity", "deformation"}


def test_simulate_config_composes():
    cfg = _compose([], name="simulate")
    validate_common(cfg)
    _instantiate(cfg)


@pytest.mark.parametrize("overrides,key", [
    (["optim.lrr=0.1"], "lrr"),
    (["optim.lr=0.1"], "lr"),  # a knob of the joint optimizers, not of algorithm1
    (["optim=adam", "optim.step_size=1"], "step_size"),
    (["material.theta_c=0.1"], "theta_c"),  # a snow knob on fixed_corotated
    (["scene.body.points=6"], "points"),  # a star knob on a disk
    (["scene=ring", "scene.body.holes=2"], "holes"),
    (["target.region.inner_ratioo=0.3"], "inner_ratioo"),
    (["loss.grid_mass.penaltyy=2"], "penaltyy"),
    (["loss.penalty=2"], "penalty"),
    (["control.strde=2"], "strde"),
])
def test_misspelled_key_names_it(overrides, key):
    with pytest.raises(ConfigCompositionException) as err:
        _compose(overrides)
    assert key in str(err.value.__cause__) or key in str(err.value)


@pytest.mark.parametrize("overrides,key", [(["sim.steps=many"], "steps"), (["material=snow", "material.theta_c=abc"],
                                                                           "theta_c"),
                                           (["scene=holes2", "scene.body.holes=two"], "holes"),
                                           (["loss.grid_mass.weight=heavy"], "weight")])
def test_wrong_type_names_it(overrides, key):
    with pytest.raises(ConfigCompositionException) as err:
        _compose(overrides)
    assert key in str(err.value.__cause__) or key in str(err.value)


@pytest.mark.parametrize("overrides,key", [
    (["sim.n_cells=3"], "sim.n_cells"), (["material.nu=0.5"], "material.nu"),
    (["optim.algorithm=sgd"], "optim.algorithm"), (["optim.algorithm=adam"], "optim.algorithm"),
    (["control.stride=0"], "control.stride"), (["control.mode=twist"], "control.mode"),
    (["material=snow", "material.theta_c=2"], "material.theta_c"),
    (["scene=ring", "scene.body.inner_ratio=1.5"], "scene.body.inner_ratio"),
    (["target=star", "target.region.points=2"], "target.region.points"),
    (["scene.body.shape=ring"], "scene.body.shape"),  # the name must be the shape the _target_ builds
    (["loss.grid_mass.penalty=-1"], "loss.grid_mass.penalty"),
    (["loss.grid_mass.weight=0"], "loss"),
    (["loss.velocity.weight=-1"], "loss.velocity.weight"),
    (["optim=adam", "optim.lr=0"], "optim.lr"),
    (["optim=adam", "optim.kind=lbfgs"], "optim.kind"),
])
def test_out_of_range_value_names_the_key(overrides, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate(_compose(overrides))


@pytest.mark.parametrize("override,key", [("+optim.lrr=1", "optim.lrr"), ("+sim.stepz=5", "sim.stepz"),
                                          ("+scene.body.pointz=3", "scene.body.pointz"), ("+seeed=1", "seeed"),
                                          ("+loss.grid_mass.refine=2", "loss.grid_mass.refine"),
                                          ("+material.theta_c=0.1", "material.theta_c")])
def test_key_added_with_plus_is_refused_naming_it(override, key):
    cfg = _compose([override])  # Hydra lets + add a key to a structured config; validation refuses it
    with pytest.raises(ConfigError, match=rf"'{key.replace('.', chr(92) + '.')}'.*'\+'"):
        validate(cfg)


def test_key_added_with_plus_is_refused_by_simulate_too():
    with pytest.raises(ConfigError, match=r"'sim\.stepz'"):
        validate_common(_compose(["+sim.stepz=5"], name="simulate"))


def test_unset_mandatory_value_names_the_key():
    with pytest.raises(ConfigError, match=r"scene\.body\.path.*must be given"):
        validate(_compose(["scene=image"]))


def test_chain_target_with_an_unknown_key_names_it():
    with pytest.raises(ConfigError, match=r"chain_targets\[0\]\.split_gapp"):
        validate(_compose(["chain=2", "chain_targets=[{split_gapp: 0.1}]"]))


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


def test_resolved_config_names_its_targets_and_rebuilds(tmp_path):
    """config_resolved.yaml carries the _target_ keys: loaded back, it builds the same objects."""
    out = str(tmp_path / "run")
    run_morph(_compose(TINY + ["optim.max_iterations=1", "logging.tensorboard=false", "material=snow"]), out)
    saved = OmegaConf.load(os.path.join(out, "config_resolved.yaml"))
    assert saved.material._target_ == "mpmtorch.physics.materials.Snow"
    assert saved.control._target_ == registry.F_CONTROL_TARGET and saved.control._partial_
    assert saved.optim._target_ == "mpmtorch.control.solvers.Algorithm1"
    assert type(build.make_material(saved.material)).__name__ == "Snow"


def test_resume_refuses_a_run_directory_of_the_old_config_layout(tmp_path):
    """A run written before configs named their _target_ (material.kind, loss.penalty, ...) cannot resume: its
    checkpoint fingerprints hash the old layout. The refusal says so and what to do."""
    over = TINY + ["optim.max_iterations=1", "logging.tensorboard=false"]
    out = str(tmp_path / "run")
    run_morph(_compose(over), out)
    path = os.path.join(out, "config_resolved.yaml")
    old = OmegaConf.to_container(OmegaConf.load(path))
    old["material"] = {"kind": "fixed_corotated", "E": 100.0, "nu": 0.3}
    old["loss"] = {"grid_mass": 1.0, "penalty": 1.0, "target_refine": 1, "position": 0.0}
    OmegaConf.save(OmegaConf.create(old), path)
    with pytest.raises(ConfigError, match=r"no _target_.*overwrite=true"):
        run_morph(_compose(over + ["resume=true"]), out)
    run_morph(_compose(over + ["overwrite=true"]), out)  # what the message says works


@pytest.mark.parametrize("change", ["material.E=50", "material=neo_hookean", "shape@target.region=star"])
def test_resume_refuses_a_mismatched_checkpoint(tmp_path, change):
    """A changed value, or another option (another _target_ with the same values), is another problem."""
    out = str(tmp_path / "run")
    run_morph(_compose(TINY + ["optim.max_iterations=1", "logging.tensorboard=false"]), out)
    with pytest.raises(CheckpointError, match="different problem"):
        run_morph(_compose(TINY + ["optim.max_iterations=1", "logging.tensorboard=false", change,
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
