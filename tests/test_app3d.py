"""The command-line apps in 3D (issue #11): sim.dim=3 options compose and run end to end, 2D and 3D never mix (the
refusal names the key and what to choose), the 3D shapes the app makes (split, scaled, point-cloud files), and the 3D
pictures and metrics (voxel IoU, ejected mass)."""

import json
import os

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from mpmtorch.app import build
from mpmtorch.app.config import ConfigError, register_configs, validate, validate_common
from mpmtorch.app.morph import run_morph
from mpmtorch.app.pictures3d import PictureContext3D
from mpmtorch.app.simulate import run_simulate
from mpmtorch.physics.grid import Grid
from mpmtorch.shapes import primitives as shp
from mpmtorch.shapes import solids
from mpmtorch.shapes.pointcloud_io import load_particles, save_particles

CONFIG_DIR = os.path.abspath(os.path.join(os.path.dirname(build.__file__), "..", "configs"))
TINY3D = ["sim.n_cells=12", "sim.steps=8", "control.stride=4", "logging.tensorboard=false", "logging.progress=false",
          "logging.render_px=48", "sim.threads=1"]


@pytest.fixture(scope="module", autouse=True)
def _registered():
    register_configs()


def _compose(overrides, name="morph"):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name=name, overrides=list(overrides))


# ------------------------------------------------------------------------------------------------ 2D and 3D apart


@pytest.mark.parametrize("overrides,key,words", [
    (["sim=small3d"], "scene.body", ["'disk' is a 2D shape", "sim.dim=3", "scene=sphere", "sim=small"]),
    (["sim=small3d", "scene=sphere"], "target.region", ["'ring' is a 2D shape", "target=torus"]),
    (["scene=sphere", "target=torus"], "scene.body", ["'sphere' is a 3D solid", "sim.dim=2", "sim=small3d"]),
    (["target=torus"], "target.region", ["'torus' is a 3D solid", "target=ring"]),
    (["sim=small3d", "scene=sphere", "target=torus", "sim.gravity=[0,-9.8]"], "sim.gravity", ["needs 3 entries"]),
    (["sim=small3d", "scene=sphere", "target=torus", "target.offset=[0,0]"], "target.offset", ["needs 3 entries"]),
    (["sim=small3d", "scene=sphere", "target=torus", "logging.render=[ellipses]"], "logging.render",
     ["F ellipses are a 2D picture"]),
    (["sim=small3d", "scene=sphere", "target=torus", "target.region.minor_radius=0.3"], "target.region.minor_radius",
     ["smaller than major_radius"]),
    (["sim=small3d", "scene=sphere", "target=torus", "sim.n_cells=300"], "sim.n_cells", ["[8, 256] for a 3D grid"]),
])
def test_2d_and_3d_do_not_mix(overrides, key, words):
    cfg = _compose(overrides)
    with pytest.raises(ConfigError) as err:
        validate(cfg)
    msg = str(err.value)
    assert msg.startswith(f"config key '{key}'"), msg
    for w in words:
        assert w in msg, (w, msg)


def test_a_2d_particle_file_on_a_3d_grid_is_refused(tmp_path):
    path = tmp_path / "disk.npz"
    save_particles(str(path), shp.sample_particles(shp.disk((0.5, 0.5), 0.3), 1 / 16, ppc=2))
    cfg = _compose(["sim=small3d", "scene=file", f"scene.body.path={path}", "target=torus"] + TINY3D)
    with pytest.raises(ConfigError, match=r"holds 2D particles but the simulation is 3D .*sim=small"):
        run_morph(cfg, str(tmp_path / "run"))
    assert not (tmp_path / "run" / "metrics.json").exists()


# ------------------------------------------------------------------------------------------------ shapes


def test_split_and_scaled_solids():
    ball = solids.sphere((0.5, 0.5, 0.5), 0.2)
    split = build.split_solid(ball, 0.1, 0.5)
    p = torch.tensor([[0.33, 0.5, 0.5], [0.52, 0.5, 0.5], [0.72, 0.5, 0.5], [0.5, 0.5, 0.5], [0.26, 0.5, 0.5]],
                     dtype=torch.float64)
    # Left half moved by -0.05 (x in [0.25, 0.45)), right half by +0.05 (x in [0.55, 0.75]), nothing in between.
    assert split.contains(p).tolist() == [True, False, True, False, True]
    assert split.bbox[0] == pytest.approx(0.25) and split.bbox[3] == pytest.approx(0.75)
    big = build.scaled_solid(ball, (0.5, 0.5, 0.5), 1.5, (0.0, 0.1, 0.0))
    assert big.contains(torch.tensor([[0.5, 0.88, 0.5], [0.5, 0.3, 0.5]], dtype=torch.float64)).tolist() == \
        [True, False]
    assert big.volume == pytest.approx(ball.volume * 1.5 ** 3)
    assert big.bbox[4] == pytest.approx(0.5 + 0.1 + 0.3)


def test_split_sphere_target_is_two_pieces_of_the_body_mass():
    cfg = _compose(["experiment=sphere_split3d"])
    validate(cfg)
    grid = build.make_grid(cfg.sim)
    body = build.make_particles(cfg.scene, cfg.material, grid, torch.float64, 0)
    tx, tm, region = build.make_target_points(cfg.target, grid, torch.float64, 0)
    assert float(tm.sum()) == pytest.approx(float(body.vol.sum()), rel=0.05)
    assert not bool(((tx[:, 0] > 0.5 - 0.079) & (tx[:, 0] < 0.5 + 0.079)).any())  # the gap
    assert int((tx[:, 0] < 0.5).sum()) == pytest.approx(int((tx[:, 0] > 0.5).sum()), rel=0.02)


def test_scaled_body_target_in_3d_maps_the_particles_one_to_one():
    cfg = _compose(["sim=small3d", "scene=sphere", "target=scaled_body", "target.scale=1.3",
                    "target.offset=[0.0,0.05,0.0]", "loss=position"])
    validate(cfg)
    grid = build.make_grid(cfg.sim)
    body = build.make_particles(cfg.scene, cfg.material, grid, torch.float64, 0)
    tx, tm, region = build.make_target_points(cfg.target, grid, torch.float64, 0, body=body)
    c = torch.tensor([0.5, 0.5, 0.5], dtype=torch.float64)
    assert torch.allclose(tx, c + 1.3 * (body.x - c) + torch.tensor([0.0, 0.05, 0.0], dtype=torch.float64))
    assert torch.equal(tm, body.vol) and bool(region.contains(tx).all())
    assert region.volume == pytest.approx(4 / 3 * np.pi * (1.3 * 0.18) ** 3)


def test_cloud_target_from_a_point_cloud_file(tmp_path):
    g = np.stack(np.meshgrid(*[np.linspace(-1, 1, 21)] * 3, indexing="ij"), -1).reshape(-1, 3)
    path = tmp_path / "ball.xyz"
    np.savetxt(path, 10.0 + 3.0 * g[(g ** 2).sum(1) <= 1.0])  # a ball of radius 3 about (10, 10, 10)
    cfg = _compose(["sim=small3d", "scene=sphere", "target=cloud", f"target.region.path={path}",
                    "target.region.size=0.4", "target.region.voxel=0.02"])
    validate(cfg)
    region = build.target_region(cfg.target)
    inside = region.contains(torch.tensor([[0.5, 0.5, 0.5], [0.5, 0.69, 0.5], [0.5, 0.75, 0.5]], dtype=torch.float64))
    assert inside.tolist() == [True, True, False]


# ------------------------------------------------------------------------------------------------ pictures, metrics


def test_3d_metrics_of_the_target_itself_and_of_a_moved_body():
    grid = Grid.cube(16)
    target = solids.torus((0.5, 0.5, 0.5), 0.22, 0.12)
    tx = solids.sample_points_3d(target, grid.dx, ppc=8)
    tm = torch.full((tx.shape[0],), grid.dx ** 3 / 8, dtype=torch.float64)
    ctx = PictureContext3D(grid, target, 48, target_x=tx, target_mass=tm)
    m = ctx.shape_metrics(tx, tm, tx)
    # Not 1: the B-spline density blurs the tube's surface by about a cell (0.88 here; 0.87 for experiment
    # sphere_to_torus3d's torus on its 24^3 grid, 0.94 on 32^3).
    assert m["iou"] > 0.85 and m["ejected_mass_fraction"] == 0.0 and m["chamfer"] == 0.0
    moved = tx + torch.tensor([0.0, 0.0, 0.2], dtype=torch.float64)  # off its plane: mostly outside
    m2 = ctx.shape_metrics(moved, tm, tx)
    assert m2["iou"] < 0.2 and m2["ejected_mass_fraction"] > 0.9 and m2["chamfer"] > 0.005
    frame = ctx.frame(tx, tm)
    assert frame.dtype == np.uint8 and frame.shape[1] >= 3 * 48
    both = ctx.final_vs_target(tx, tm)
    assert both.shape[0] > frame.shape[0]  # the result's row above the target's


@pytest.mark.parametrize("material", ["fixed_corotated", "snow", "fluid"])
def test_a_3d_morph_runs_end_to_end(material, tmp_path):
    cfg = _compose(["experiment=sphere_to_torus3d", f"material={material}", "optim.max_iterations=2"] + TINY3D
                   + ["logging.tensorboard=true"])
    out = tmp_path / "run"
    m = run_morph(cfg, str(out))
    assert m["loss"] < m["initial_loss"]
    for k in ("iou", "ejected_mass_fraction", "mass_outside_target", "chamfer", "ejected_density"):
        assert k in m and np.isfinite(m[k]) or k == "ejected_density", k
    assert 0.0 <= m["iou"] <= 1.0 and 0.0 <= m["ejected_mass_fraction"] <= 1.0
    for f in ("metrics.json", "final.npz", "animation.gif", "animation_last.png", "final_turntable.gif",
              "controls.pt"):
        assert (out / f).exists(), f
    assert load_particles(str(out / "final.npz")).particles.x.shape[1] == 3
    assert any(n.startswith("events.") for n in os.listdir(out / "tensorboard"))
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["n_particles"] == m["n_particles"]


def test_a_3d_simulation_with_set_F(tmp_path):
    cfg = _compose(["sim=small3d", "scene=box", "sim.n_cells=12", "sim.steps=6", "logging.render_px=48",
                    "set_F=[0.9,0,0,0,1,0,0,0,1.1]"], name="simulate")
    validate_common(cfg)
    m = run_simulate(cfg, str(tmp_path / "sim"))
    assert m["steps"] == 6 and len(m["momentum"]) == 3
    assert (tmp_path / "sim" / "animation.gif").exists()
    bad = _compose(["sim=small3d", "scene=box", "set_F=[0.9,0,0,1]"], name="simulate")
    with pytest.raises(ConfigError, match=r"set_F': needs 9 entries \[F00, F01, F02"):
        run_simulate(bad, str(tmp_path / "bad"))
