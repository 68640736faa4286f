"""Faithful figures: the views of ``logging.render`` compose (several at once) and land in every output (GIF, MP4,
TensorBoard, poster); metrics.json records which rule stopped each stage and the Fig. 5 observations."""

import json
import os

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from mpmtorch.app import build
from mpmtorch.app import pictures
from mpmtorch.app.config import ConfigError, register_configs, validate
from mpmtorch.app.morph import run_morph
from mpmtorch.physics.grid import Grid
from mpmtorch.pictures import animation
from mpmtorch.shapes import primitives as P

CONFIG_DIR = os.path.abspath(os.path.join(os.path.dirname(build.__file__), "..", "configs"))
TINY = ["sim.n_cells=16", "sim.steps=20", "control.stride=10", "logging.progress=false", "logging.render_px=64",
        "optim.max_iterations=1"]


@pytest.fixture(scope="module", autouse=True)
def _registered():
    register_configs()


def _compose(overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name="morph", overrides=overrides)


def _context(kinds, target_x=True):
    grid = Grid.square(16)
    shape = P.disk((0.5, 0.5), 0.5)
    x = P.sample_points(shape, grid.dx, ppc=4)
    mass = torch.full((x.shape[0],), grid.dx ** 2 / 4, dtype=torch.float64)
    ctx = pictures.PictureContext(grid, shape, 64, rest_density=1.0, render_kinds=kinds,
                                  target_x=x * 1.1 - 0.05 if target_x else None)
    return ctx, x, mass


def test_the_config_lists_the_render_kinds_the_pictures_know():
    cfg = _compose(["logging.render=[mass,points,ellipses]"])
    validate(cfg)
    assert tuple(cfg.logging.render) == pictures.RENDER_KINDS


def test_an_unknown_render_kind_names_the_key():
    with pytest.raises(ConfigError, match=r"logging\.render"):
        validate(_compose(["logging.render=[mass,splats]"]))
    with pytest.raises(ValueError, match="logging.render"):
        pictures.check_render(["mass", "splats"])


@pytest.mark.parametrize("with_targets", [True, False], ids=["target points", "target mask"])
def test_views_compose_side_by_side(with_targets):
    ctx, x, mass = _context(["mass", "points", "ellipses"], target_x=with_targets)
    F = torch.tensor([[1.5, 0.0], [0.0, 0.5]], dtype=torch.float64).expand(x.shape[0], 2, 2)
    views = ctx.views(x, mass, F)
    assert len(views) == 3 and all(v.shape == (ctx.height, ctx.width, 3) for v in views)
    red = np.array(pictures.PARTICLE_COLOR)
    green = np.array(pictures.TARGET_POINT_COLOR)
    for v in views[1:]:  # the particles are red; the target is drawn in green over them
        assert (np.abs(v.astype(int) - red).sum(-1) == 0).any()
        assert (np.abs(v.astype(int) - 255).sum(-1) > 0).mean() > 0.1
    assert (views[1] != views[2]).any()  # F ellipses differ from dots
    one = ctx.frame(x, mass, F)
    single, _, _ = _context(["mass"])
    assert one.shape[1] > 3 * ctx.width and single.frame(x, mass).shape == (ctx.height, ctx.width, 3)
    assert not (views[1] == green).all(-1).all()


def test_edge_width_is_small_for_a_sharp_body_and_ejected_density_is_low_for_thin_mass():
    ctx, x, mass = _context(["mass"])
    m = ctx.shape_metrics(x, mass, x)
    assert m["iou"] > 0.8 and m["ejected_mass_fraction"] < 0.05
    assert 0 < m["edge_width_cells"] < 2.5
    # A few particles far outside: ejected, and at a low density (spread thin).
    far = torch.tensor([[0.1, 0.1], [0.9, 0.9]], dtype=torch.float64)
    m2 = ctx.shape_metrics(torch.cat([x, far]), torch.cat([mass, mass[:2]]), x)
    assert m2["ejected_mass_fraction"] > 0 and m2["ejected_density"] < 0.3


def test_render_options_reach_every_output(tmp_path):
    cfg = _compose(TINY + ["logging.render=[mass,points,ellipses]", "logging.tensorboard=true"])
    out = str(tmp_path / "run")
    metrics = run_morph(cfg, out)
    for f in ("animation.gif", "animation_last.png"):
        assert os.path.getsize(os.path.join(out, f)) > 0
    if animation.mp4_available():
        assert os.path.getsize(os.path.join(out, "animation.mp4")) > 0
    from PIL import Image

    with Image.open(os.path.join(out, "animation_last.png")) as im:
        assert im.width > 2 * im.height  # three labelled views side by side
    assert any(n.startswith("events") for n in os.listdir(os.path.join(out, "tensorboard")))
    saved = json.load(open(os.path.join(out, "metrics.json")))
    assert saved["stop_reason"] in ("max_iterations", "converged") and saved["stop_reason"] == metrics["stop_reason"]
    assert saved["stages"][0]["stop_reason"] == saved["stop_reason"]
    for key in ("ejected_density", "edge_width_cells"):
        assert key in saved


def test_early_stop_is_configurable_and_recorded(tmp_path):
    cfg = _compose(TINY + ["logging.tensorboard=false", "logging.mp4=false", "optim.max_iterations=5",
                           "optim.early_stop_rel_tol=0.99"])
    metrics = run_morph(cfg, str(tmp_path / "run"))
    assert metrics["stop_reason"] in ("early_stop", "converged") and metrics["iterations"] == 1
    assert metrics["converged"] == (metrics["stop_reason"] == "converged")
    with pytest.raises(ConfigError, match="early_stop_rel_tol"):
        validate(_compose(["optim.early_stop_rel_tol=-1"]))
