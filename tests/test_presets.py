"""The quality presets (mpmtorch/configs/quality/): each composes and validates, command-line overrides still win,
and the draft preset runs end to end and reproduces the figures its file documents (issue 7's speed-accuracy study,
docs/study/speed_accuracy.md)."""

import os
import re
import time
import warnings

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from mpmtorch.app import build
from mpmtorch.app.config import register_configs, validate
from mpmtorch.app.morph import run_morph
from mpmtorch.physics.stability import StabilityWarning

CONFIG_DIR = os.path.abspath(os.path.join(os.path.dirname(build.__file__), "..", "configs"))
PRESETS_2D = ("draft", "balanced", "final")
# The 3D presets (sim.dim=3), measured on experiment=sphere_to_torus3d, and composed with it (a 3D scene and target).
PRESETS_3D = ("draft3d", "balanced3d", "final3d")
PRESETS = PRESETS_2D + PRESETS_3D
EXPERIMENT_3D = "experiment=sphere_to_torus3d"
# The keys every preset sets (the study's axes).
PRESET_KEYS = ("sim.n_cells", "sim.cfl", "sim.steps", "scene.ppc", "target.ppc", "control.stride",
               "optim.max_iterations", "optim.tol")
# What the study ran on top of a preset (experiments/study/experiment/study_base.yaml): no logging, one thread.
STUDY_OVERRIDES = ["logging=quiet", "logging.image_every=1000000", "logging.frames_every=1000000", "sim.threads=1"]
# A fresh draft run must match the documented figures within these. The run is deterministic on one CPU; another
# CPU or compiler rounds differently and a line search may then accept a different step, hence the slack.
LOSS_RTOL = 0.15
IOU_ATOL = 0.03
EJECTED_ATOL = 0.03
DRAFT_WALL_LIMIT_S = 30.0
DRAFT3D_WALL_LIMIT_S = 60.0


@pytest.fixture(scope="module", autouse=True)
def _registered():
    register_configs()


def _compose(overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name="morph", overrides=list(overrides))


def _with_scene(name, overrides):
    """A 3D preset needs a 3D scene and target (a 2D one is refused): the experiment it was measured on."""
    return ([EXPERIMENT_3D] if name in PRESETS_3D else []) + list(overrides)


def _preset_file(name):
    return os.path.join(CONFIG_DIR, "quality", f"{name}.yaml")


def _documented(name) -> dict:
    """The `# measured: key=value ...` figures of a preset file."""
    with open(_preset_file(name)) as f:
        text = f.read()
    line = next((ln for ln in text.splitlines() if ln.startswith("# measured:")), None)
    assert line is not None, f"quality/{name}.yaml has no '# measured:' line"
    return {k: float(v) for k, v in re.findall(r"(\w+)=([0-9.eE+-]+)", line)}


def test_every_preset_is_listed():
    found = sorted(os.path.splitext(f)[0] for f in os.listdir(os.path.join(CONFIG_DIR, "quality")) if f.endswith(".yaml"))
    assert found == sorted(PRESETS)


@pytest.mark.parametrize("name", PRESETS)
def test_preset_composes_validates_and_sets_its_keys(name):
    cfg = _compose(_with_scene(name, [f"quality={name}"]))
    validate(cfg)
    raw = OmegaConf.load(_preset_file(name))
    for key in PRESET_KEYS:
        assert OmegaConf.select(raw, key) is not None, f"quality/{name}.yaml does not set {key}"
        assert OmegaConf.select(cfg, key) == OmegaConf.select(raw, key), key
    # The horizon is whole control intervals from step 0, and the objects build.
    assert cfg.sim.steps >= cfg.control.stride
    grid = build.make_grid(cfg.sim)
    particles = build.make_particles(cfg.scene, cfg.material, grid, torch.float64, 0)
    build.make_simulator(cfg.sim, cfg.material, grid, particles)
    build.make_controls(cfg.control, cfg.sim.steps, particles)
    figures = _documented(name)
    for key in ("loss", "iou", "ejected", "wall_s"):
        assert key in figures, f"quality/{name}.yaml documents no {key}="


@pytest.mark.parametrize("name", PRESETS)
def test_preset_keeps_the_physical_horizon(name):
    # steps * cfl / n_cells is the horizon in units of dx / c: the presets keep the base's (60 * 0.5 / 32), in 3D too.
    cfg = _compose(_with_scene(name, [f"quality={name}"]))
    horizon = cfg.sim.steps * cfg.sim.cfl / cfg.sim.n_cells
    assert horizon == pytest.approx(60 * 0.5 / 32, rel=0.03)


def test_command_line_overrides_win_over_a_preset():
    cfg = _compose(["quality=final", "sim.n_cells=40", "optim=adam"])
    validate(cfg)
    assert cfg.sim.n_cells == 40
    assert cfg.optim.algorithm == "adam"
    assert cfg.optim.max_iterations == OmegaConf.load(_preset_file("final")).optim.max_iterations


def test_draft_runs_end_to_end_and_matches_its_documented_quality(tmp_path):
    doc = _documented("draft")
    cfg = _compose(["quality=draft", "overwrite=true"] + STUDY_OVERRIDES)
    threads = torch.get_num_threads()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            t0 = time.perf_counter()
            m = run_morph(cfg, str(tmp_path / "draft"))
            wall = time.perf_counter() - t0
    finally:
        torch.set_num_threads(threads)
    assert wall < DRAFT_WALL_LIMIT_S, f"draft took {wall:.1f} s"
    # A preset must not sit at the edge of the dt guard (sim.cfl leaves room for the speeds the controls create).
    assert not [w for w in caught if issubclass(w.category, StabilityWarning)]
    assert m["iterations"] <= cfg.optim.max_iterations
    assert m["stages"][-1]["rejected_nonfinite"] == 0
    assert m["loss"] == pytest.approx(doc["loss"], rel=LOSS_RTOL)
    assert m["iou"] == pytest.approx(doc["iou"], abs=IOU_ATOL)
    assert m["ejected_mass_fraction"] == pytest.approx(doc["ejected"], abs=EJECTED_ATOL)
    assert m["loss"] < 0.1 * m["initial_loss"]
    for f in ("metrics.json", "final.npz", "controls.pt"):
        assert (tmp_path / "draft" / f).exists()


def test_3d_presets_need_a_3d_scene():
    with pytest.raises(Exception, match=r"'disk' is a 2D shape but the simulation is 3D"):
        validate(_compose(["quality=draft3d"]))


def test_draft3d_runs_end_to_end_and_matches_its_documented_quality(tmp_path):
    doc = _documented("draft3d")
    cfg = _compose([EXPERIMENT_3D, "quality=draft3d", "overwrite=true"] + STUDY_OVERRIDES)
    threads = torch.get_num_threads()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            t0 = time.perf_counter()
            m = run_morph(cfg, str(tmp_path / "draft3d"))
            wall = time.perf_counter() - t0
    finally:
        torch.set_num_threads(threads)
    assert wall < DRAFT3D_WALL_LIMIT_S, f"draft3d took {wall:.1f} s"
    assert not [w for w in caught if issubclass(w.category, StabilityWarning)]
    assert m["stages"][-1]["rejected_nonfinite"] == 0
    assert m["loss"] == pytest.approx(doc["loss"], rel=LOSS_RTOL)
    assert m["iou"] == pytest.approx(doc["iou"], abs=IOU_ATOL)
    assert m["ejected_mass_fraction"] == pytest.approx(doc["ejected"], abs=EJECTED_ATOL)
    assert m["loss"] < 0.5 * m["initial_loss"]
