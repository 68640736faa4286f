"""Beyond F (report §6): control kinds and losses on the Control protocol, each with a float64 gradient check, bad-value
errors and a config option.

§6.1 optimal-transport position targets (POT: exact / Sinkhorn, re-matching); §6.2 a target sampled at the refined
grid's density; §6.4 material-parameter controls from the command line (controls=[F,material]); §6.5 particles that
carry colour, the colour grid loss and colour rendering; §6.6 mass controls (positive, total optionally conserved) and
the density (normalized grid-mass) loss. The named experiments run end to end in tests/test_experiments.py.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from PIL import Image

from mpmtorch import Controls, FControl, FixedCorotated, Grid, MaterialControl, Particles, Simulator
from mpmtorch.app import build
from mpmtorch.app.config import ConfigError, register_configs, validate
from mpmtorch.control import MassControl
from mpmtorch.control.losses import (ColorGridLoss, CompositeLoss, DensityLoss, GridMassLoss, OTPositionLoss,
                                     VelocityPenalty, WeightedTerm, ot_coupling)
from mpmtorch.control.solvers import Algorithm1, ControlProblem
from mpmtorch.physics.particles import State
from mpmtorch.pictures.render import render_colors
from mpmtorch.shapes.images import image_colors

ot = pytest.importorskip("ot", reason="the optimal-transport loss needs POT (pip install pot)")

CONFIG_DIR = os.path.abspath(os.path.join(os.path.dirname(build.__file__), "..", "configs"))
DATA = os.path.abspath(os.path.join(os.path.dirname(build.__file__), "..", "data"))
GRID = Grid.square(16)
N, T, DT = 60, 30, 5e-4
f64 = torch.float64

pytestmark = pytest.mark.usefixtures("one_thread")


def disk(n: int = N, seed: int = 0, c=(0.5, 0.55), r=0.18) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    th = 2 * math.pi * torch.rand(n, dtype=f64, generator=gen)
    rad = r * torch.rand(n, dtype=f64, generator=gen).sqrt()
    return torch.stack([c[0] + rad * th.cos(), c[1] + rad * th.sin()], 1)


def body(n: int = N) -> Particles:
    p = Particles.uniform(disk(n), 1.0, GRID.dx ** 2 / 4, 500.0, 0.3)
    gen = torch.Generator().manual_seed(5)
    d = p.x - torch.tensor([0.5, 0.55], dtype=f64)
    p.v = 2.0 * torch.stack([-d[:, 1], d[:, 0]], 1) + 0.3 * torch.randn(n, 2, dtype=f64, generator=gen)
    return p


def sim() -> Simulator:
    return Simulator(GRID, [FixedCorotated()], dt=DT, gravity=(0.0, -9.8))


def state_at(x: torch.Tensor) -> State:
    n = x.shape[0]
    return State(x, torch.zeros_like(x), x.new_zeros(n, 2, 2), torch.eye(2, dtype=x.dtype).expand(n, 2, 2).clone())


def directional_check(f, params, label: str, h: float = 1e-5, rtol: float = 1e-6) -> float:
    """Backward of f against a central difference along a random direction; returns the relative error."""
    loss = f(params)
    grads = torch.autograd.grad(loss, params)
    gen = torch.Generator().manual_seed(11)
    dirs = [torch.randn(p.shape, dtype=f64, generator=gen) for p in params]
    analytic = sum(float((g * d).sum()) for g, d in zip(grads, dirs))
    with torch.no_grad():
        plus = float(f([p + h * d for p, d in zip(params, dirs)]))
        minus = float(f([p - h * d for p, d in zip(params, dirs)]))
    fd = (plus - minus) / (2 * h)
    err = abs(analytic - fd) / max(abs(analytic), abs(fd))
    print(f"{label}: backward {analytic:.12e} fd {fd:.12e} rel err {err:.2e}")
    assert err < rtol, (label, analytic, fd)
    return err


@pytest.fixture(scope="module")
def _registered():
    register_configs()


def compose_morph(overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name="morph", overrides=overrides)


# ------------------------------------------------------------------------------------------ §6.4 material control


@pytest.mark.usefixtures("_registered")
def test_controls_compose_from_the_command_line():
    for kinds, want in (("[F,material]", (FControl, MaterialControl)), ("[material]", (MaterialControl,)),
                        ("[F,mass]", (FControl, MassControl)), ("[F,material,mass]", (FControl, MaterialControl,
                                                                                        MassControl))):
        cfg = compose_morph([f"controls={kinds}", "sim.n_cells=16"])
        validate(cfg)
        grid = build.make_grid(cfg.sim)
        p = build.make_particles(cfg.scene, cfg.material, grid, f64, 0)
        cs = build.make_control_set(cfg, 20, p)
        assert isinstance(cs, Controls) and tuple(type(c) for c in cs) == want
        if "material" in kinds:
            mc = cs["material"]
            assert mc.steps == list(range(0, 20, cfg.material_control.stride)) and mc.max_log_ratio == 1.0


@pytest.mark.usefixtures("_registered")
@pytest.mark.parametrize("overrides, key", [
    (["controls=[F,spring]"], "controls"),
    (["controls=[F,F]"], "controls"),
    (["controls=[]"], "controls"),
    (["material_control.nu_range=[-0.5,0.5]"], "material_control.nu_range"),
    (["material_control.stride=0"], "material_control.stride"),
    (["controls=[material]", "material.nu=0.499"], "material.nu"),
    (["mass_control.max_log_ratio=-1"], "mass_control.max_log_ratio"),
    (["mass_control.step_scale=0"], "mass_control.step_scale"),
    (["material_control.step_scale=-1"], "material_control.step_scale"),
    (["loss.ot_position.method=greedy"], "loss.ot_position.method"),
    (["loss.ot_position.reg=0"], "loss.ot_position.reg"),
    (["loss.color.weight=1"], "scene.color"),
    (["scene.color=true"], "scene.color"),
    (["target.mass_from_image=true"], "target.mass_from_image"),
    (["loss.grid_mass.weight=0", "loss.velocity.weight=1"], "loss"),
])
def test_bad_beyond_f_config_values_name_the_key(overrides, key):
    with pytest.raises(ConfigError, match=f"config key '{key}'"):
        validate(compose_morph(overrides))


def test_material_control_bad_values_are_refused():
    p = body()
    with pytest.raises(ValueError, match="E0 must be positive"):
        MaterialControl.every(10, T, -p.E, p.nu)
    with pytest.raises(ValueError, match="inside nu_range"):
        MaterialControl.every(10, T, p.E, torch.full_like(p.nu, 0.5))
    with pytest.raises(ValueError, match="nu_range"):
        MaterialControl.every(10, T, p.E, p.nu, nu_range=(-0.5, 0.5))


# ------------------------------------------------------------------------------------------ §6.6 mass control


def test_mass_control_is_positive_neutral_and_conserves_the_total():
    p = body()
    mc = MassControl.every(0, T, p.mass, requires_grad=False)
    assert mc.steps == [0]
    assert torch.allclose(mc.values(0), p.mass, rtol=1e-14)
    with torch.no_grad():
        mc.controls[0].copy_(torch.linspace(-30.0, 30.0, N, dtype=f64))
    m = mc.values(0)
    assert bool((m > 0).all()) and math.isclose(float(m.sum()), float(p.mass.sum()), rel_tol=1e-12)
    free = MassControl(p.mass, {0: torch.full((N,), math.log(2.0), dtype=f64)}, conserve=False, max_log_ratio=3.0)
    assert float(free.values(0).sum()) > 1.9 * float(p.mass.sum())
    # Acting changes the body's masses from its step on; an untouched body (no mass control) keeps its own.
    b = sim().prepare(p)
    _, b2 = mc.act(0, p.initial_state(), b)
    assert torch.equal(b2.mass, m) and torch.equal(b.mass, p.mass)
    with pytest.raises(ValueError, match="mass0 must be positive"):
        MassControl.every(0, T, -p.mass)
    with pytest.raises(ValueError, match="must be a \\[60\\] tensor"):
        MassControl(p.mass, {0: torch.zeros(3, dtype=f64)})
    # state_dict round trip; another scene's masses are refused.
    again = MassControl.from_state_dict(mc.state_dict())
    assert torch.equal(again.values(0), m)
    with pytest.raises(ValueError, match="other base masses"):
        MassControl.every(0, T, 2 * p.mass).load_state_dict(mc.state_dict())


@pytest.mark.parametrize("conserve", [True, False])
def test_mass_control_gradient_through_a_rollout_matches_finite_differences(conserve):
    """d(density loss + velocity penalty)/ds through a rollout, the loss weighing the controlled masses."""
    p, s = body(), sim()
    target = disk(90, seed=3, c=(0.45, 0.5), r=0.15)
    s0 = 0.3 * torch.randn(N, dtype=f64, generator=torch.Generator().manual_seed(2))

    def f(params):
        mc = MassControl(p.mass, {0: params[0], 10: params[1]}, conserve=conserve, max_log_ratio=2.0)
        dens = DensityLoss(target, torch.full((90,), 1.0, dtype=f64), GRID, mc.final_mass, penalty=3.0)
        vel = VelocityPenalty(mc.final_mass)
        final = s.rollout(p, T, Controls([mc])).final
        return dens(final) + 10.0 * vel(final)

    directional_check(f, [s0.clone().requires_grad_(), (-s0).clone().requires_grad_()], f"mass control conserve="
                      f"{conserve}")


def test_density_loss_compares_distributions_and_its_gradient_checks():
    x = disk(50, seed=1)
    m = torch.rand(50, dtype=f64, generator=torch.Generator().manual_seed(4)) + 0.5
    target = disk(70, seed=2, c=(0.48, 0.52))
    tm = torch.full((70,), 2.0, dtype=f64)
    loss = DensityLoss(target, tm, GRID, m, penalty=2.0)
    # Invariant to the total of either side: scaling all masses changes nothing.
    assert math.isclose(float(loss(state_at(x))), float(DensityLoss(target, 7 * tm, GRID, 3 * m, penalty=2.0)
                                                          (state_at(x))), rel_tol=1e-12)
    assert float(DensityLoss(x, m, GRID, m)(state_at(x))) < 1e-28
    torch.autograd.gradcheck(lambda xx, mm: DensityLoss(target, tm, GRID, mm, penalty=2.0)(state_at(xx)),
                             (x.clone().requires_grad_(), m.clone().requires_grad_()))
    with pytest.raises(ValueError, match="masses must be positive"):
        DensityLoss(target, -tm, GRID, m)


# ------------------------------------------------------------------------------------------ §6.1 OT positions


def test_ot_exact_match_of_equal_sets_is_a_permutation():
    y = disk(40, seed=7)
    perm = torch.randperm(40, generator=torch.Generator().manual_seed(1))
    x = y[perm] + 1e-4
    loss = OTPositionLoss(y, torch.ones(40, dtype=f64), x, torch.ones(40, dtype=f64), method="emd")
    assert torch.allclose(loss.matched, y[perm], atol=1e-12)
    assert float(loss(state_at(x))) < 40 * 1e-8


def test_ot_matches_sets_of_different_sizes_and_sinkhorn_approaches_the_exact_plan():
    x = disk(50, seed=1)
    y = disk(120, seed=2, c=(0.4, 0.45), r=0.1)
    a, b = torch.ones(50, dtype=f64), torch.ones(120, dtype=f64)
    exact = ot_coupling(x, a, y, b, "emd")
    assert exact.shape == (50, 120)
    assert torch.allclose(exact.sum(1), a / 50, atol=1e-12) and torch.allclose(exact.sum(0), b / 120, atol=1e-12)
    emd = OTPositionLoss(y, b, x, a, method="emd")
    sink = OTPositionLoss(y, b, x, a, method="sinkhorn", reg=1e-3)
    err = float((emd.matched - sink.matched).norm() / emd.matched.norm())
    print(f"sinkhorn (reg 1e-3) vs exact barycentric matches: rel diff {err:.2e}")
    assert err < 0.02
    assert OTPositionLoss(y, b, x, a, method="auto", exact_max=10).method == "auto"  # above exact_max: sinkhorn
    # Its gradient is x - y_matched with the matches held (float64 gradcheck).
    torch.autograd.gradcheck(lambda xx: emd(state_at(xx)), (x.clone().requires_grad_(),))


def test_ot_rematches_every_k_iterations():
    x = disk(30, seed=1)
    y = disk(45, seed=2, c=(0.4, 0.5))
    loss = OTPositionLoss(y, torch.ones(45, dtype=f64), x, torch.ones(30, dtype=f64), rematch_every=2)
    terms = CompositeLoss([WeightedTerm(loss, 1.0)])
    assert terms.tracks_iterations and loss.matches == 1
    moved = state_at(x + torch.tensor([-0.1, 0.0], dtype=f64))
    assert terms.on_iteration(1, moved) == [] and terms.on_iteration(2, moved) == ["ot_position"]
    assert loss.matches == 2
    assert not CompositeLoss([WeightedTerm(GridMassLoss(y, torch.ones(45, dtype=f64), GRID, torch.ones(30,
                                                         dtype=f64)), 1.0)]).tracks_iterations


def test_ot_bad_values_are_refused():
    x, y = disk(10), disk(12, seed=3)
    one, one12 = torch.ones(10, dtype=f64), torch.ones(12, dtype=f64)
    with pytest.raises(ValueError, match="method must be one of"):
        OTPositionLoss(y, one12, x, one, method="greedy")
    with pytest.raises(ValueError, match="reg must be positive"):
        OTPositionLoss(y, one12, x, one, reg=0.0)
    with pytest.raises(ValueError, match="rematch_every must be >= 0"):
        OTPositionLoss(y, one12, x, one, rematch_every=-1)
    with pytest.raises(ValueError, match="masses must be positive"):
        OTPositionLoss(y, -one12, x, one)
    with pytest.raises(ValueError, match="non-empty"):
        OTPositionLoss(y[:0], one12[:0], x, one)


def test_ot_position_loss_drives_a_rollout_and_algorithm1_lowers_it():
    p, s = body(), sim()
    y = disk(100, seed=4, c=(0.45, 0.5), r=0.12)
    loss = CompositeLoss([WeightedTerm(OTPositionLoss(y, torch.ones(100, dtype=f64), p.x, p.mass), 1.0)])
    problem = ControlProblem(s, p, T, FControl.every(10, T, N, "add", requires_grad=False), loss)
    with torch.no_grad():
        start = float(problem.evaluate()[0])
    res = Algorithm1(step_size=0.5, max_iterations=2).run(problem)
    assert res.loss < start


# ------------------------------------------------------------------------------------------ §6.2 refined target


@pytest.mark.usefixtures("_registered")
def test_target_is_sampled_at_the_refined_grid_density():
    cfg = compose_morph(["target=star", "sim.n_cells=16", "loss.grid_mass.target_refine=3"])
    grid = build.make_grid(cfg.sim)
    assert build.target_refine(cfg.loss) == 3
    coarse = build.make_target_points(cfg.target, grid, f64, 0)
    fine = build.make_target_points(cfg.target, grid, f64, 0, refine=3)
    ratio = fine[0].shape[0] / coarse[0].shape[0]
    assert 7.0 < ratio < 11.0, ratio
    assert math.isclose(float(fine[1].sum()), float(coarse[1].sum()), rel_tol=0.1)  # the same target area


# ------------------------------------------------------------------------------------------ §6.5 colour


def test_image_colors_follow_the_picture_and_an_all_white_picture_is_refused(tmp_path):
    path = os.path.join(DATA, "painting_a.png")
    top, bottom = torch.tensor([[0.5, 0.68]], dtype=f64), torch.tensor([[0.5, 0.32]], dtype=f64)
    c = image_colors(path, torch.cat([top, bottom, torch.tensor([[0.05, 0.05]], dtype=f64)]), size=0.4)
    assert c[0, 0] > 0.8 and c[0, 2] < 0.3  # red band on top
    assert c[1, 2] > 0.8 and c[1, 0] < 0.3  # blue band at the bottom
    assert torch.equal(c[2], torch.ones(3, dtype=f64))  # outside the picture: white paper
    white = str(tmp_path / "white.png")
    Image.new("RGB", (16, 16), (255, 255, 255)).save(white)
    with pytest.raises(ValueError, match="all white"):
        image_colors(white, top)


def test_particles_color_is_optional_and_costs_the_rollout_nothing():
    p = body()
    with pytest.raises(ValueError, match=r"color must be an \[N, 3\]"):
        Particles(p.x, p.mass, p.vol, p.E, p.nu, p.material, color=torch.ones(N, 4, dtype=f64))
    with pytest.raises(ValueError, match=r"color must lie in \[0, 1\]"):
        Particles(p.x, p.mass, p.vol, p.E, p.nu, p.material, color=-torch.ones(N, 3, dtype=f64))
    coloured = Particles(p.x, p.mass, p.vol, p.E, p.nu, p.material, v=p.v, color=torch.rand(N, 3, dtype=f64))
    a, b = sim().rollout(p, 10).final, sim().rollout(coloured, 10).final
    assert torch.equal(a.x, b.x)
    both = coloured.cat(p)
    assert both.color.shape == (2 * N, 3) and torch.equal(both.color[N:], torch.ones(N, 3, dtype=f64))
    assert p.cat(p).color is None


def test_color_grid_loss_gradient_and_bad_values():
    x = disk(40, seed=1)
    color = torch.rand(40, 3, dtype=f64, generator=torch.Generator().manual_seed(3))
    y = disk(50, seed=2, c=(0.47, 0.5))
    ycol = torch.rand(50, 3, dtype=f64, generator=torch.Generator().manual_seed(4))
    m, ym = torch.full((40,), 0.5, dtype=f64), torch.full((50,), 0.4, dtype=f64)
    loss = ColorGridLoss(y, ym, ycol, GRID, m, color, penalty=2.0)
    assert float(ColorGridLoss(x, m, color, GRID, m, color)(state_at(x))) < 1e-28
    torch.autograd.gradcheck(lambda xx, mm: ColorGridLoss(y, ym, ycol, GRID, mm, color, penalty=2.0)(state_at(xx)),
                             (x.clone().requires_grad_(), m.clone().requires_grad_()))
    assert float(loss(state_at(x))) > 0
    with pytest.raises(ValueError, match="all white"):
        ColorGridLoss(y, ym, torch.ones(50, 3, dtype=f64), GRID, m, color)
    with pytest.raises(ValueError, match="carry no colour"):
        ColorGridLoss(y, ym, ycol, GRID, m, None)
    with pytest.raises(ValueError, match=r"target_color must be \[50, 3\]"):
        ColorGridLoss(y, ym, ycol[:3], GRID, m, color)
    with pytest.raises(ValueError, match=r"must lie in \[0, 1\]"):
        ColorGridLoss(y, ym, ycol, GRID, m, color + 1.0)


def test_color_loss_gradient_through_a_rollout_matches_finite_differences():
    p, s = body(), sim()
    color = torch.rand(N, 3, dtype=f64, generator=torch.Generator().manual_seed(3))
    y = disk(80, seed=2, c=(0.47, 0.5))
    ycol = torch.rand(80, 3, dtype=f64, generator=torch.Generator().manual_seed(4))
    loss = ColorGridLoss(y, torch.full((80,), 0.3, dtype=f64), ycol, GRID, p.mass, color)
    U0 = 0.05 * torch.randn(N, 2, 2, dtype=f64, generator=torch.Generator().manual_seed(6))
    directional_check(lambda ps: loss(s.rollout(p, T, FControl({0: ps[0]}, "add")).final),
                      [U0.requires_grad_()], "colour grid loss")


def test_render_colors_shows_the_paint():
    x = disk(400, seed=1, r=0.2)
    color = torch.zeros(400, 3, dtype=f64)
    color[:, 0] = 1.0  # red paint
    img = render_colors(x, torch.full((400,), GRID.dx ** 2 / 4, dtype=f64), color, GRID.origin, GRID.dx, GRID.res,
                        reference_density=1.0, pixels_per_cell=4, drop_outside=True)
    H, W, _ = img.shape
    centre = img[H // 2 - 4, W // 2]  # y up: the disk centre sits at y = 0.55
    assert centre[0] > 200 and centre[1] < 80 and centre[2] < 80
    assert tuple(img[2, 2]) == (255, 255, 255)
    with pytest.raises(ValueError, match="color must be"):
        render_colors(x, torch.ones(400, dtype=f64), color[:3], GRID.origin, GRID.dx, GRID.res)


@pytest.mark.usefixtures("_registered")
def test_painting_experiment_builds_coloured_particles_and_target():
    cfg = compose_morph(["experiment=painting", "sim.n_cells=16"])
    validate(cfg)
    grid = build.make_grid(cfg.sim)
    p = build.make_particles(cfg.scene, cfg.material, grid, f64, 0)
    tx, tm, _ = build.make_target_points(cfg.target, grid, f64, 0)
    tc = build.make_target_colors(cfg.target, tx)
    assert p.color.shape == (p.n, 3) and tc.shape == (tx.shape[0], 3)
    # Red, green and blue paint on both sides, no white paint inside the pictures.
    for c in (p.color, tc):
        assert float(c.min(1).values.max()) < 0.7
        assert all(float((c.argmax(1) == k).float().mean()) > 0.15 for k in range(3))


# ------------------------------------------------------------------------------------------ per-kind Algorithm 1 step


def _algorithm1_twin(problem, step_size: float, iterations: int, max_trials: int = 8, shrink: float = 0.5,
                     armijo: float = 1e-4) -> list:
    """The normalized Algorithm 1 of F-only runs as it was before per-kind steps, written out in plain torch: per
    control step k in order, g = dL/dU_k from the state at k (rolled out from the start), d = g / |g|, halve the step
    until L(U - a d) <= L(U) - c a <g, d>. Returns the loss after each temporal iteration."""
    (U_by_step,) = [c.controls for c in problem.controls]
    steps, losses = sorted(U_by_step), []
    with torch.no_grad():
        loss = float(problem.evaluate()[0])
    for _ in range(iterations):
        for k in steps:
            U = U_by_step[k]
            with torch.no_grad():
                state_k = problem.evaluate(keep=[k])[2].states[k] if k else problem.initial_state
            U.requires_grad_(True)
            total = problem.evaluate(state_k.detach(), k)[0]
            (g,) = torch.autograd.grad(total, [U])
            U.requires_grad_(False)
            base, gn = float(total.detach()), float(g.norm())
            d = g / gn
            slope, alpha = float((g * d).sum()), step_size
            for _ in range(max_trials):
                old = U.clone()
                with torch.no_grad():
                    U.sub_(alpha * d)
                    new = float(problem.evaluate(state_k.detach(), k)[0])
                if new <= base - armijo * alpha * slope:
                    loss = new
                    break
                with torch.no_grad():
                    U.copy_(old)
                alpha *= shrink
        losses.append(loss)
    return losses


def _f_problem():
    p, s = body(), sim()
    target = disk(N, seed=3, c=(0.45, 0.5), r=0.15)
    loss = CompositeLoss([WeightedTerm(GridMassLoss(target, torch.full((N,), float(p.mass[0]), dtype=f64), GRID,
                                                    p.mass), 1.0)])
    return ControlProblem(s, p, T, FControl.every(10, T, N, "add", requires_grad=False), loss)


def test_per_kind_steps_leave_f_only_runs_bit_identical():
    """F alone: per-kind normalization, one joint norm and a plain-torch twin of the old Algorithm 1 agree bit for bit
    (losses and controls)."""
    runs = {}
    for per_kind in (True, False):
        problem = _f_problem()
        res = Algorithm1(step_size=0.5, max_iterations=3, normalize_per_kind=per_kind).run(problem)
        runs[per_kind] = ([h.loss for h in res.history], [U.clone() for U in problem.controls.parameters()])
    twin_problem = _f_problem()
    twin = _algorithm1_twin(twin_problem, 0.5, 3)
    assert runs[True][0] == runs[False][0] == twin, (runs[True][0], runs[False][0], twin)
    for a, b, c in zip(runs[True][1], runs[False][1], twin_problem.controls.parameters()):
        assert torch.equal(a, b) and torch.equal(a, c)


def _two_kind_problem(kind: str, step_scale: float = 1.0):
    """F every 10 steps with a mass control held from step 0 (density loss toward a target with a heavy half) or a
    material control every 10 steps (grid-mass loss), under gravity."""
    p, s = body(), sim()
    target = disk(90, seed=3, c=(0.45, 0.5), r=0.15)
    F = FControl.every(10, T, N, "add", requires_grad=False)
    if kind == "mass":
        c = MassControl.every(0, T, p.mass, requires_grad=False, max_log_ratio=2.0, step_scale=step_scale)
        tmass = torch.where(target[:, 0] < 0.45, 3.0, 1.0).to(f64)
        term = DensityLoss(target, tmass, GRID, c.final_mass, penalty=3.0)
    else:
        c = MaterialControl.every(10, T, p.E, p.nu, requires_grad=False, max_log_ratio=1.0, step_scale=step_scale)
        term = GridMassLoss(target, torch.full((90,), float(p.mass.sum()) / 90, dtype=f64), GRID, p.mass)
    return ControlProblem(s, p, T, Controls([F, c]), CompositeLoss([WeightedTerm(term, 1.0)])), F, c


def _first_step_moves(kind: str, step_scale: float = 1.0, **kw):
    """|U_0| and |s_0| (the two kinds' controls at step 0, from neutral) after one temporal iteration."""
    problem, F, c = _two_kind_problem(kind, step_scale)
    with torch.no_grad():
        start = float(problem.evaluate()[0])
    res = Algorithm1(step_size=0.5, max_iterations=1, **kw).run(problem)
    assert res.history[0].accepted and res.loss < start
    return float(F.controls[0].norm()), float(c.controls[0].norm()), res.history[0]


def test_joint_f_and_mass_run_moves_both_kinds_by_the_same_normalized_step():
    f0, m0, rec = _first_step_moves("mass")
    # Per kind, at step 0 both kinds move by the accepted step length (one line search, one halving for both).
    assert f0 > 0 and m0 > 0 and math.isclose(f0, m0, rel_tol=1e-9), (f0, m0)
    assert set(rec.extra["move_by_kind"]) == {"F", "mass"} and rec.extra["move_by_kind"]["mass"] > 0
    assert rec.extra["grad_norm_by_kind"]["mass"] > 0
    # A kind's step_scale sets how far it moves relative to F.
    fq, mq, _ = _first_step_moves("mass", step_scale=0.25)
    assert math.isclose(mq, 0.25 * fq, rel_tol=1e-9), (fq, mq)
    # One norm over both: the kinds move in the ratio of their raw gradients instead.
    fj, mj, rec = _first_step_moves("mass", normalize_per_kind=False)
    g = rec.extra["grad_norm_by_kind"]
    print(f"F + mass: |U_0|, |s_0| per kind {f0:.3e}, {m0:.3e}; one norm {fj:.3e}, {mj:.3e} (|g| F {g['F']:.3e}, "
          f"mass {g['mass']:.3e})")
    assert not math.isclose(fj, mj, rel_tol=0.05)


def test_per_kind_step_moves_the_material_control_that_one_norm_leaves_almost_still():
    fj, ej, rec = _first_step_moves("material", normalize_per_kind=False)
    g = rec.extra["grad_norm_by_kind"]
    assert g["material"] < 0.05 * g["F"], g  # raw gradients two orders apart: F takes the whole step
    assert ej < 0.05 * fj, (fj, ej)
    f0, e0, _ = _first_step_moves("material")
    assert e0 > 0 and math.isclose(f0, e0, rel_tol=1e-9), (f0, e0)
    print(f"F + material: |U_0|, |s_0| one norm {fj:.3e}, {ej:.3e}; per kind {f0:.3e}, {e0:.3e}")


def test_step_scale_bad_values_and_round_trip():
    p = body()
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="step_scale must be a finite number > 0"):
            MassControl.every(0, T, p.mass, step_scale=bad)
        with pytest.raises(ValueError, match="step_scale must be a finite number > 0"):
            MaterialControl.every(10, T, p.E, p.nu, step_scale=bad)
    mc = MaterialControl.every(10, T, p.E, p.nu, step_scale=0.3)
    assert MaterialControl.from_state_dict(mc.state_dict()).step_scale == 0.3
    assert MassControl.from_state_dict(MassControl.every(0, T, p.mass, step_scale=2.0).state_dict()).step_scale == 2.0
    from mpmtorch.control.checkpoint import validate_control_state
    sd = mc.state_dict()
    sd["step_scale"] = -1.0
    with pytest.raises(ValueError, match="step_scale"):
        validate_control_state(sd)
    # A state_dict from before step scales loads with scale 1.
    old = MassControl.every(0, T, p.mass).state_dict()
    del old["step_scale"]
    assert MassControl.from_state_dict(old).step_scale == 1.0


# ------------------------------------------------------------------------------------------ fig5: detached mass


def test_detached_mass_counts_mass_cut_off_from_the_body_not_a_body_out_of_shape():
    """The report's "ejected" mass is mass flung off the body. A body not yet in shape has much mass outside the
    target (ejected_mass_fraction) but none detached; a droplet flung away is detached, at a low density."""
    from mpmtorch.app.pictures import PictureContext
    from mpmtorch.shapes import primitives as P

    grid = Grid.square(32)
    target = P.disk((0.5, 0.5), 0.5)  # diameter 0.5
    ctx = PictureContext(grid, target, 128, rest_density=1.0)
    square = P.sample_points(P.rectangle((0.5, 0.5), (0.5, 0.5)), grid.dx, ppc=4)  # its corners stick out
    mass = torch.full((square.shape[0],), grid.dx ** 2 / 4, dtype=f64)
    m = ctx.shape_metrics(square, mass, square)
    assert m["ejected_mass_fraction"] > 0.1  # outside the disk: the corners
    assert m["detached_mass_fraction"] == 0.0 and math.isnan(m["detached_density"])
    assert m["ejected_density"] > 0.4  # the corners are solid body
    # A few particles far from the body: detached, spread thin.
    drops = torch.tensor([[0.1, 0.1], [0.9, 0.9], [0.1, 0.9]], dtype=f64)
    x2, m2 = torch.cat([square, drops]), torch.cat([mass, mass[:3]])
    d = ctx.shape_metrics(x2, m2, square)
    assert math.isclose(d["detached_mass_fraction"], 3 / x2.shape[0], rel_tol=1e-12)
    assert d["detached_density"] < 0.3 and d["ejected_mass_fraction"] > d["detached_mass_fraction"]
    # A dense blob outside the target and apart from the body is detached too (not joined to the main piece).
    blob = P.sample_points(P.disk((0.12, 0.12), 0.12), grid.dx, ppc=4)
    x3 = torch.cat([square, blob])
    m3 = torch.full((x3.shape[0],), grid.dx ** 2 / 4, dtype=f64)
    b = ctx.shape_metrics(x3, m3, square)
    assert math.isclose(b["detached_mass_fraction"], blob.shape[0] / x3.shape[0], rel_tol=1e-12)
