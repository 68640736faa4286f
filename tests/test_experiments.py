"""The report's scenes as named experiments: each runs end to end at a tiny size; the config options they added
(one-to-one body targets, split shapes, chain-target checks) behave; Fig. 2's body relaxes to the predicted rest
shape."""

import glob
import os

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from mpmtorch.app import build
from mpmtorch.app.config import ConfigError, DiskConfig, register_configs, validate
from mpmtorch.app.morph import run_morph
from mpmtorch.app.simulate import run_simulate
from mpmtorch.shapes.pointcloud_io import load_particles

CONFIG_DIR = os.path.abspath(os.path.join(os.path.dirname(build.__file__), "..", "configs"))
TINY = ["sim.n_cells=16", "sim.steps=20", "logging.tensorboard=false", "logging.progress=false",
        "logging.render_px=64"]
MORPH_EXPERIMENTS = sorted(os.path.splitext(os.path.basename(p))[0]
                           for p in glob.glob(os.path.join(CONFIG_DIR, "experiment", "*.yaml")))
STUDY_DIR = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "experiments", "study"))
STUDY_EXPERIMENTS = sorted(os.path.splitext(os.path.basename(p))[0]
                           for p in glob.glob(os.path.join(STUDY_DIR, "experiment", "*.yaml")))
SIMULATE_EXPERIMENTS = sorted(os.path.splitext(os.path.basename(p))[0]
                              for p in glob.glob(os.path.join(CONFIG_DIR, "simulate_experiment", "*.yaml")))
REPORT_SCENES = {"fig1_topology", "fig3_expand", "fig3_jump", "fig4_genus2_to_4", "fig4_genus1_to_4",
                 "fig4_genus2_to_0", "fig5_star_unconverged", "fig5_star_converged", "fig6_heart_chain",
                 "fig7_star_no_penalty", "fig7_star_penalty"}


@pytest.fixture(scope="module", autouse=True)
def _registered():
    register_configs()


def _compose(overrides, name="morph"):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name=name, overrides=overrides)


def test_every_report_scene_has_an_experiment():
    assert REPORT_SCENES <= set(MORPH_EXPERIMENTS)
    assert "fig2_set_F" in SIMULATE_EXPERIMENTS


@pytest.mark.parametrize("path", sorted(glob.glob(os.path.join(CONFIG_DIR, "experiment", "fig*.yaml")) +
                                        glob.glob(os.path.join(CONFIG_DIR, "simulate_experiment", "*.yaml"))))
def test_experiment_file_names_its_command_and_full_quality_knob(path):
    name = os.path.splitext(os.path.basename(path))[0]
    lines = open(path).read().splitlines()
    assert lines[0] == "# @package _global_"
    assert lines[1].startswith("# python3 -m mpmtorch.app.") and lines[1].endswith(f"experiment={name}")
    assert any(line.startswith("# full quality:") for line in lines)


@pytest.mark.parametrize("name", MORPH_EXPERIMENTS)
def test_morph_experiment_runs_end_to_end(name, tmp_path):
    cfg = _compose([f"experiment={name}", "optim.max_iterations=1"] + TINY)
    out = str(tmp_path / name)
    metrics = run_morph(cfg, out)
    assert metrics["iterations"] <= int(cfg.chain)
    assert np.isfinite(metrics["loss"]) and metrics["loss"] <= metrics["stages"][0]["initial_loss"] + 1e-12
    for key in ("iou", "ejected_mass_fraction", "threads"):
        assert key in metrics
    for f in ("metrics.json", "final.npz", "animation.gif", "controls.pt"):
        assert os.path.exists(os.path.join(out, f)), f
    for stage in range(1, int(cfg.chain)):
        assert os.path.exists(os.path.join(out, f"final_stage{stage}.npz"))


@pytest.mark.parametrize("name", STUDY_EXPERIMENTS)
def test_study_experiment_composes_and_runs(name, tmp_path):
    """experiments/study (read with --config-dir) composes onto the packaged configs and runs at a tiny size."""
    cfg = _compose([f"hydra.searchpath=[file://{STUDY_DIR}]", f"experiment={name}", "optim.max_iterations=1",
                    f"output_root={tmp_path}"] + TINY)
    validate(cfg)
    threads = torch.get_num_threads()
    try:
        metrics = run_morph(cfg, str(tmp_path / name))
    finally:
        torch.set_num_threads(threads)  # the study runs on one thread
    assert np.isfinite(metrics["loss"])


@pytest.mark.parametrize("name", SIMULATE_EXPERIMENTS)
def test_simulate_experiment_runs_end_to_end(name, tmp_path):
    cfg = _compose([f"simulate_experiment={name}"] + TINY, name="simulate")
    metrics = run_simulate(cfg, str(tmp_path / name))
    assert metrics["steps"] == 20 and metrics["controls"] == "set"


def test_fig2_body_relaxes_to_the_predicted_rest_shape(tmp_path):
    """F set to [[0.8, 0], [0.2, 0.8]]: at rest and unrotated, x0 -> c + (F F^T)^(-1/2) (x0 - c)."""
    cfg = _compose(["simulate_experiment=fig2_set_F", "logging.frames_every=500", "logging.render_px=64"],
                   name="simulate")
    run_simulate(cfg, str(tmp_path))
    x0 = load_particles(str(tmp_path / "initial.npz")).particles.x.numpy()
    x = load_particles(str(tmp_path / "final.npz")).particles.x.numpy()
    F = np.asarray(list(cfg.set_F)).reshape(2, 2)
    w, q = np.linalg.eigh(F @ F.T)
    c = x0.mean(0)
    predicted = c + (x0 - c) @ (q @ np.diag(w ** -0.5) @ q.T).T
    rms = np.sqrt(((x - predicted) ** 2).sum(1).mean())
    assert rms < 0.05 / cfg.sim.n_cells  # a twentieth of a cell; the shape itself moves by ~0.05 world units


# --------------------------------------------------------------------------------------------------- body targets


def test_body_target_is_the_body_mapped_one_to_one():
    cfg = _compose(["target=scaled_body", "target.scale=1.5", "target.offset=[0.05,-0.02]",
                    "scene.body.center=[0.45,0.5]"])
    validate(cfg)
    grid = build.make_grid(cfg.sim)
    body = build.make_particles(cfg.scene, cfg.material, grid, torch.float64, 0)
    x, mass, region = build.make_target_points(cfg.target, grid, torch.float64, 0, body=body)
    c = torch.tensor([0.45, 0.5], dtype=torch.float64)
    torch.testing.assert_close(x, c + 1.5 * (body.x - c) + torch.tensor([0.05, -0.02], dtype=torch.float64))
    torch.testing.assert_close(mass.sum() * cfg.scene.density, body.mass.sum())
    assert region.center == pytest.approx((0.5, 0.48)) and region.size == pytest.approx((0.6, 0.6))
    assert bool(region.contains(x).float().mean() > 0.98)


def test_body_target_follows_scene_overrides():
    cfg = _compose(["target=scaled_body", "scene=heart", "scene.body.size=[0.3,0.3]"])
    assert cfg.target.region.shape == "heart" and list(cfg.target.region.size) == [0.3, 0.3]


def test_position_loss_without_a_one_to_one_target_says_how_to_fix_it(tmp_path):
    cfg = _compose(["loss=position", "target=ring", "optim.max_iterations=1"] + TINY)
    with pytest.raises(ConfigError, match="target.kind=body"):
        run_morph(cfg, str(tmp_path))


@pytest.mark.parametrize("override,key", [("target.kind=mirror", "target.kind"), ("target.scale=0", "target.scale"),
                                          ("scene.body.split_gap=-0.1", "scene.body.split_gap")])
def test_bad_target_values_name_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate(_compose(["target=scaled_body", override]))


def test_body_target_refuses_chain_targets():
    with pytest.raises(ConfigError, match="chain_targets"):
        validate(_compose(["target=scaled_body", "chain=2", "chain_targets=[{split_gap: 0.1}]"]))


def test_chain_targets_are_validated_as_shapes():
    with pytest.raises(ConfigError, match=r"chain_targets\[1\]\.split_gap"):
        validate(_compose(["experiment=fig6_heart_chain", "chain_targets=[{split_gap: 0.1},{split_gap: -1}]"]))


# --------------------------------------------------------------------------------------------------- split shapes


def test_split_shape_moves_the_halves_apart_and_keeps_the_area():
    s = OmegaConf.merge(OmegaConf.structured(DiskConfig), {"size": [0.4, 0.4], "split_gap": 0.2})
    whole = build.make_shape(OmegaConf.merge(s, {"split_gap": 0.0}))
    split = build.make_shape(s)
    dx = 1 / 256
    assert split.bbox == pytest.approx((0.2, 0.3, 0.8, 0.7))
    assert split.contains(torch.tensor([[0.5, 0.5], [0.35, 0.5], [0.65, 0.5], [0.25, 0.5]])).tolist() == \
        [False, True, True, True]
    n_whole = build.shp.sample_points(whole, dx).shape[0]
    n_split = build.shp.sample_points(split, dx).shape[0]
    assert abs(n_split - n_whole) <= 0.01 * n_whole
