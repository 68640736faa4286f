"""Kinds as objects: materials declare hooks, controls follow one protocol.

Materials: a user-defined plastic material with its own named state runs through the simulator's hooks (no branch on
a type); the St. Venant-Kirchhoff example of the README (rest state, finite-difference stress vs energy). Controls:
FControl keeps ControlSchedule's API; a material-parameter control (E, nu) acts from its steps on, its float64
gradients match finite differences through a rollout, and Algorithm 1 / Adam optimize it alone and together with an F
control; checkpoints and controls files of the old layout still load, new ones round-trip, bad ones are refused.
"""

from __future__ import annotations

import ast
import inspect
import math
from pathlib import Path

import pytest
import torch

import mpmtorch
from mpmtorch import (Control, Controls, ControlSchedule, FControl, FixedCorotated, Grid, Material, MaterialControl,
                      Particles, Simulator, Snow)
from mpmtorch.app.outputs import load_controls, save_controls
from mpmtorch.control.checkpoint import CheckpointError, load_checkpoint, load_controls_into, save_checkpoint
from mpmtorch.control.losses import CompositeLoss, PositionLoss, WeightedTerm
from mpmtorch.control.solvers import Algorithm1, ControlProblem, JointOptimizer
from mpmtorch.physics.materials_stvk import StVenantKirchhoff

ROOT = Path(__file__).resolve().parents[1]
GRID = Grid.square(16)
N, T, DT = 80, 40, 5e-4
f64 = torch.float64

pytestmark = pytest.mark.usefixtures("one_thread")


def disk(n: int = N, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    th = 2 * math.pi * torch.rand(n, dtype=f64, generator=gen)
    r = 0.18 * torch.rand(n, dtype=f64, generator=gen).sqrt()
    return torch.stack([0.5 + r * th.cos(), 0.55 + r * th.sin()], 1)


def body(n: int = N, E: float = 500.0, nu: float = 0.3) -> Particles:
    p = Particles.uniform(disk(n), 1.0, GRID.dx ** 2 / 4, E, nu)
    gen = torch.Generator().manual_seed(5)
    # A swirl plus noise: the body deforms, so its elasticity matters.
    d = p.x - torch.tensor([0.5, 0.55], dtype=f64)
    p.v = 2.0 * torch.stack([-d[:, 1], d[:, 0]], 1) + 0.3 * torch.randn(n, 2, dtype=f64, generator=gen)
    return p


def sim(materials=None, backend="compiled") -> Simulator:
    return Simulator(GRID, materials or [FixedCorotated()], dt=DT, gravity=(0.0, -9.8), backend=backend)


class Weights:
    def __init__(self, n: int = N, seed: int = 1):
        gen = torch.Generator().manual_seed(seed)
        self.wx = torch.randn(n, 2, dtype=f64, generator=gen)
        self.wF = torch.randn(n, 2, 2, dtype=f64, generator=gen)

    def __call__(self, s) -> torch.Tensor:
        return (self.wx * s.x).sum() + 0.1 * (self.wF * s.F).sum()


# ------------------------------------------------------------------------------------------------ layers


def test_physics_does_not_import_the_control_layer():
    for path in (ROOT / "mpmtorch" / "physics").glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                name = "." * node.level + (node.module or "")
                assert "control" not in name, f"{path.name} imports {name}"


def test_simulator_has_no_branch_on_a_material_type():
    src = inspect.getsource(mpmtorch.physics.simulator)
    for name in ("Snow", "Fluid", "NeoHookean", "TorchStress"):
        assert name not in src, name
    assert src.count("isinstance(m") == src.count("isinstance(m, Material)")  # the argument check only


# ------------------------------------------------------------------------------------------------ materials


class Damage(Material):
    """A test material with its own plastic state: fixed-corotated whose Lame parameters fall with a damage variable
    that accumulates the shear |F - F^T| after every step (capped at 0.9)."""

    kernel_id = 0
    plastic_state = ("damage",)

    def initial_plastic(self, name, n, dtype, device):
        return torch.zeros(n, dtype=dtype, device=device)

    def harden(self, mu, lam, plastic):
        keep = 1.0 - plastic["damage"]
        return mu * keep, lam * keep

    def project(self, F, plastic):
        shear = (F - F.transpose(1, 2)).square().sum((1, 2)).sqrt()
        return F, {"damage": (plastic["damage"] + shear).clamp(max=0.9)}


def test_a_new_plastic_material_with_its_own_state():
    p = body()
    p.material = (torch.arange(N) % 3 == 0).long()  # a third is Damage
    s = sim([FixedCorotated(), Damage()])
    state = s.initial_state(p)
    assert set(state.plastic) == {"damage"} and state.Jp is None
    out = s.rollout(p, T, keep=(20,))
    dmg = out.final.plastic["damage"]
    assert bool((dmg[p.material == 1] > 0).all()) and bool((dmg[p.material == 0] == 0).all())
    # The damage softens the body: the trajectory differs from plain fixed-corotated.
    plain = sim([FixedCorotated(), FixedCorotated()]).rollout(p, T).final
    assert not torch.allclose(plain.x, out.final.x)
    # Checkpointed segments carry named plastic state; gradients flow through the hooks.
    x = p.x.clone().requires_grad_()
    q = Particles(x=x, mass=p.mass, vol=p.vol, E=p.E, nu=p.nu, material=p.material, v=p.v)
    again = s.rollout(q, T, checkpoint_every=7).final
    assert torch.equal(again.plastic["damage"], dmg) and torch.equal(again.x, out.final.x)
    again.x.sum().backward()
    assert bool(torch.isfinite(x.grad).all()) and float(x.grad.abs().max()) > 0


def test_material_hooks_are_declared_not_inferred():
    assert not FixedCorotated().declares("project") and not FixedCorotated().plastic
    assert Snow().declares("project") and Snow().declares("harden") and Snow().plastic_state == ("Jp",)
    assert mpmtorch.Fluid().declares("reset") and not mpmtorch.Fluid().declares("harden")
    b = sim([FixedCorotated(), Snow(), Damage()]).prepare(body())  # only group 0 has particles
    assert not (b.torch_groups or b.harden_groups or b.project_groups or b.reset_groups or b.plastic_state)


def test_a_state_without_the_plastic_state_is_refused():
    p = body()
    with pytest.raises(ValueError, match=r"lacks the plastic state \['Jp'\] that material Snow carries"):
        sim([Snow()]).rollout(p, 1, state=p.initial_state())
    assert sim([Snow()]).rollout(p, 1, state=p.initial_state(plastic=True)).final.Jp is not None


def test_stvk_rest_state_has_zero_stress():
    m = StVenantKirchhoff()
    n = 7
    mu, lam = torch.full((n,), 30.0, dtype=f64), torch.full((n,), 50.0, dtype=f64)
    eye = torch.eye(2, dtype=f64).expand(n, 2, 2)
    assert torch.equal(m.stress(eye, mu, lam), torch.zeros(n, 2, 2, dtype=f64))
    th = torch.linspace(0.1, 3.0, n, dtype=f64)
    R = torch.stack([torch.stack([th.cos(), -th.sin()], -1), torch.stack([th.sin(), th.cos()], -1)], -2)
    assert float(m.stress(R, mu, lam).abs().max()) < 1e-13  # rotations are rest states too
    assert float(m.energy(R, mu, lam).abs().max()) < 1e-28


def test_stvk_stress_matches_finite_differences_of_its_energy():
    """tau = P F^T with P = d psi / dF: <P, D> against the central difference of psi along random D."""
    m = StVenantKirchhoff()
    gen = torch.Generator().manual_seed(3)
    n = 16
    F = torch.eye(2, dtype=f64) + 0.3 * torch.randn(n, 2, 2, dtype=f64, generator=gen)
    D = torch.randn(n, 2, 2, dtype=f64, generator=gen)
    mu = 10.0 + torch.rand(n, dtype=f64, generator=gen)
    lam = 20.0 + torch.rand(n, dtype=f64, generator=gen)
    P = m.stress(F, mu, lam) @ torch.linalg.inv(F).transpose(1, 2)
    h = 1e-6
    fd = (m.energy(F + h * D, mu, lam) - m.energy(F - h * D, mu, lam)) / (2 * h)
    analytic = (P * D).sum((1, 2))
    assert float(((analytic - fd).abs() / analytic.abs().clamp_min(1e-3)).max()) < 1e-8


def test_stvk_in_a_simulation():
    p = body()
    x = p.x.clone().requires_grad_()
    q = Particles(x=x, mass=p.mass, vol=p.vol, E=p.E, nu=p.nu, material=p.material, v=p.v)
    final = sim([StVenantKirchhoff()]).rollout(q, T).final
    ref = sim([StVenantKirchhoff()], backend="reference").rollout(p, T).final
    assert torch.allclose(final.x, ref.x, rtol=0, atol=1e-12)
    final.x.sum().backward()
    assert bool(torch.isfinite(x.grad).all())


# ------------------------------------------------------------------------------------------------ F controls


def test_fcontrol_keeps_the_control_schedule_api():
    assert ControlSchedule is FControl
    # Today's ControlSchedule.every arguments, in order; `dim` (3D) was added after them as a keyword.
    assert list(inspect.signature(FControl.every).parameters) == ["stride", "steps", "n", "mode", "dtype", "device",
                                                                  "requires_grad", "dim"]
    c = FControl.every(10, 35, 4, "multiply")
    assert c.steps == [0, 10, 20, 30] and len(c) == 4 and c.mode == "multiply"
    assert all(U.requires_grad for U in c.parameters()) and c.get(5) is None
    assert torch.equal(c.neutral(10)[0], torch.eye(2, dtype=f64).expand(4, 2, 2))
    assert isinstance(c, Control) and c.parameters_at(10) == [c.get(10)] and c.parameters_at(11) == []


def test_several_controls_together_and_as_a_list():
    p = body()
    gen = torch.Generator().manual_seed(2)
    a = FControl({0: 0.01 * torch.randn(N, 2, 2, dtype=f64, generator=gen)}, "add")
    b = FControl({10: torch.eye(2, dtype=f64) + 0.01 * torch.randn(N, 2, 2, dtype=f64, generator=gen)}, "multiply")
    with pytest.raises(ValueError, match="distinct"):
        Controls([a, b])
    both = Controls([a, FControl(b.controls, "multiply", name="F2")])
    assert both.steps == [0, 10] and both.parameters() == [a.get(0), b.get(10)]
    assert both.parameters_at(10) == [b.get(10)] and both["F2"].mode == "multiply"
    s = sim()
    with torch.no_grad():
        as_list = s.rollout(p, 20, [a, b]).final
        chained = s.rollout(p, 10, b, state=s.rollout(p, 10, a).final, start_step=10).final
        collected = s.rollout(p, 20, both).final
    assert torch.equal(as_list.x, chained.x) and torch.equal(collected.x, chained.x)
    rebuilt = Controls.from_state_dict(both.state_dict())
    assert [c.name for c in rebuilt] == ["F", "F2"] and rebuilt["F2"].mode == "multiply"
    with pytest.raises(TypeError, match="act"):
        s.rollout(p, 2, {0: torch.zeros(N, 2, 2, dtype=f64)})


# ------------------------------------------------------------------------------------------------ material control


CONTROL_STEPS = (0, 15, 30)


def material_control(p: Particles, scale: float = 0.2, seed: int = 4, requires_grad: bool = False):
    gen = torch.Generator().manual_seed(seed)
    s = {t: (scale * torch.randn(p.n, 2, dtype=f64, generator=gen)).requires_grad_(requires_grad)
         for t in CONTROL_STEPS}
    return MaterialControl(p.E, p.nu, s)


def test_material_control_acts_from_its_step_on():
    p = body()
    s = sim()
    log2 = math.log(2.0)
    mc = MaterialControl(p.E, p.nu, {20: torch.stack([torch.full((N,), log2, dtype=f64),
                                                      torch.zeros(N, dtype=f64)], 1)})
    E, nu = mc.values(20)
    assert torch.allclose(E, 2 * p.E, rtol=1e-15) and torch.allclose(nu, p.nu, rtol=0, atol=1e-15)
    with torch.no_grad():
        plain = s.rollout(p, 40, keep=(20,))
        ctrl = s.rollout(p, 40, mc, keep=(20,))
        assert torch.equal(ctrl.states[20].x, plain.states[20].x)  # nothing changes before step 20
        stiff = Particles(x=p.x, mass=p.mass, vol=p.vol, E=E, nu=nu, material=p.material, v=p.v)
        by_hand = s.rollout(stiff, 20, state=plain.states[20], start_step=20).final
        assert torch.equal(ctrl.final.x, by_hand.x)
        assert not torch.allclose(ctrl.final.x, plain.final.x)
        # Algorithm 1 restarts between control steps from a cached state: the held values are found there.
        mid = s.rollout(p, 15, mc, state=s.rollout(p, 25, mc).final, start_step=25).final
        assert torch.equal(mid.x, ctrl.final.x)


def test_material_control_neutral_and_bounds():
    p = body()
    mc = MaterialControl.every(10, 30, p.E, p.nu, requires_grad=False)
    assert mc.steps == [0, 10, 20] and torch.equal(mc.values(0)[0], p.E)
    assert torch.allclose(mc.values(0)[1], p.nu, rtol=0, atol=1e-15)
    for U in mc.parameters():
        U.copy_(torch.tensor([[50.0, 50.0]], dtype=f64).expand(N, 2))
    E, nu = mc.values(10)
    assert bool((nu < 0.5).all()) and bool((nu > -1).all()) and bool((E > 0).all())
    bounded = MaterialControl(p.E, p.nu, {0: torch.full((N, 2), 50.0, dtype=f64)}, max_log_ratio=2.0)
    assert float(bounded.values(0)[0].max()) <= math.exp(2.0) * 500.0 * (1 + 1e-12)
    with pytest.raises(ValueError, match="nu_range"):
        MaterialControl(p.E, p.nu, {}, nu_range=(-0.5, 0.6))
    with pytest.raises(ValueError, match=r"\[80, 2\]"):
        MaterialControl(p.E, p.nu, {0: torch.zeros(N, 3, dtype=f64)})


@pytest.mark.parametrize("checkpoint_every", [0, 7])
def test_material_control_gradient_matches_finite_differences(checkpoint_every):
    p = body()
    s = sim()
    w = Weights()
    mc = material_control(p, requires_grad=True)
    loss = w(s.rollout(p, T, mc, checkpoint_every=checkpoint_every).final)
    loss.backward()
    grads = [mc.controls[t].grad for t in CONTROL_STEPS]
    assert all(g is not None and float(g.abs().max()) > 0 for g in grads)
    gen = torch.Generator().manual_seed(9)
    dirs = [torch.randn(N, 2, dtype=f64, generator=gen) for _ in CONTROL_STEPS]
    analytic = sum(float((g * d).sum()) for g, d in zip(grads, dirs))
    base = {t: mc.controls[t].detach().clone() for t in CONTROL_STEPS}

    def f(h):
        shifted = MaterialControl(p.E, p.nu, {t: base[t] + h * d for t, d in zip(CONTROL_STEPS, dirs)})
        with torch.no_grad():
            return float(w(s.rollout(p, T, shifted).final))

    h = 1e-5
    fd = (f(h) - f(-h)) / (2 * h)
    err = abs(analytic - fd) / max(abs(analytic), abs(fd))
    print(f"material control: backward {analytic:.12e} fd {fd:.12e} rel err {err:.2e}")
    assert err < 1e-6 and abs(analytic) > 1e-6


def test_material_control_compiled_matches_reference():
    p = body()
    res = {}
    for backend in ("compiled", "reference"):
        mc = material_control(p, requires_grad=True)
        final = sim(backend=backend).rollout(p, T, mc).final
        Weights()(final).backward()
        res[backend] = (final.x.detach(), [mc.controls[t].grad for t in CONTROL_STEPS])
    assert torch.allclose(res["compiled"][0], res["reference"][0], rtol=0, atol=1e-12)
    for a, b in zip(res["compiled"][1], res["reference"][1]):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-12 * float(b.abs().max()))


def reachable_problem(controls_of, steps: int = 30):
    """A position target made by a stiffer / softer body: reachable by a material control."""
    p = body()
    s = sim()
    true = MaterialControl(p.E, p.nu, {0: torch.stack([torch.full((N,), 1.0, dtype=f64),
                                                       torch.full((N,), -1.0, dtype=f64)], 1)})
    with torch.no_grad():
        target = s.rollout(p, steps, true).final.x
    loss = CompositeLoss([WeightedTerm(PositionLoss(target), 1e4)])
    return ControlProblem(s, p, steps, controls_of(p, steps), loss)


def _initial(problem):
    with torch.no_grad():
        return float(problem.evaluate()[0])


def material_only(p, steps):
    return MaterialControl.every(15, steps, p.E, p.nu, requires_grad=False)


def material_and_F(p, steps):
    return Controls([FControl.every(15, steps, p.n, "add", requires_grad=False),
                     MaterialControl.every(15, steps, p.E, p.nu, requires_grad=False)])


# Adam moves every entry by about lr per iteration: F entries are far more potent than log-moduli here.
@pytest.mark.parametrize("controls_of,adam_lr", [(material_only, 0.05), (material_and_F, 1e-4)],
                         ids=["material", "material+F"])
@pytest.mark.parametrize("kind", ["algorithm1", "adam"])
def test_solvers_optimize_material_controls(controls_of, adam_lr, kind):
    solver = Algorithm1(step_size=2.0, max_iterations=4) if kind == "algorithm1" else \
        JointOptimizer("adam", lr=adam_lr, max_iterations=8)
    problem = reachable_problem(controls_of)
    l0 = _initial(problem)
    result = solver.run(problem)
    assert result.loss < 0.5 * l0, (l0, result.loss)
    moved = {c.name: any(float(U.abs().max()) > 0 for U in c.parameters()) for c in problem.controls}
    assert all(moved.values()), moved
    assert all(not U.requires_grad for U in problem.controls.parameters())


# ------------------------------------------------------------------------------------------------ files


def test_checkpoint_of_the_old_layout_loads(tmp_path):
    """A version-1 checkpoint ({step: U} F controls, the solver's state) loads into today's controls."""
    fp = {"config": "abc", "stage": 1, "n_particles": 4, "steps": 20, "mode": "add", "stride": 10}
    old_U = {0: torch.full((4, 2, 2), 0.01, dtype=f64), 10: torch.full((4, 2, 2), -0.02, dtype=f64)}
    solver_state = {"iteration": 3, "converged": False, "history": []}
    path = tmp_path / "checkpoint_stage1.pt"
    torch.save({"format": "mpmtorch-checkpoint", "version": 1, "fingerprint": fp, "controls": old_U,
                "solver": solver_state, "extra": {"done": False}}, path)
    data = load_checkpoint(str(path), fp)
    controls = Controls.of(FControl.every(10, 20, 4, "add", requires_grad=False))
    load_controls_into(controls, data, str(path))
    assert all(torch.equal(controls["F"].get(k), old_U[k]) for k in old_U)
    solver = Algorithm1()
    solver.load_state_dict(data["solver"])
    assert solver.iteration == 3
    # A run with other controls refuses it clearly.
    both = Controls([FControl.every(10, 20, 4, "add"), MaterialControl.every(10, 20, torch.ones(4, dtype=f64),
                                                                             torch.full((4,), 0.3, dtype=f64))])
    with pytest.raises(CheckpointError, match="do not fit"):
        load_controls_into(both, data, str(path))
    with pytest.raises(CheckpointError, match="do not fit"):
        load_controls_into(Controls.of(FControl.every(5, 20, 4, "add")), data, str(path))
    torch.save({"format": "mpmtorch-checkpoint", "version": 7, "fingerprint": fp, "controls": {}}, path)
    with pytest.raises(CheckpointError, match="format version 7"):
        load_checkpoint(str(path), fp)


def test_checkpoint_round_trip_with_two_kinds(tmp_path):
    p = body()
    fp = {"config": "x", "n_particles": N}
    a = material_and_F(p, 30)
    for U in a.parameters():
        U.add_(0.01)
    path = str(tmp_path / "ck.pt")
    save_checkpoint(path, fp, a, {"iteration": 1})
    b = material_and_F(p, 30)
    load_controls_into(b, load_checkpoint(path, fp), path)
    assert all(torch.equal(u, w) for u, w in zip(a.parameters(), b.parameters()))
    with torch.no_grad():
        a["material"].controls[15][0, 0] = float("nan")
    save_checkpoint(path, fp, a, {})
    with pytest.raises(CheckpointError, match="non-finite"):
        load_checkpoint(path, fp)


def test_controls_files_old_and_new(tmp_path):
    p = body()
    old = tmp_path / "old.pt"
    U = {0: torch.full((N, 2, 2), 0.01, dtype=f64)}
    torch.save({"mode": "add", "controls": U}, old)  # the layout before control kinds
    loaded = load_controls(str(old))
    assert loaded.describe() == "add" and torch.equal(loaded["F"].get(0), U[0])
    both = material_and_F(p, 30)
    for U in both.parameters():
        U.add_(0.02)
    save_controls(str(tmp_path / "controls.pt"), both)
    again = load_controls(str(tmp_path), dtype=torch.float32)
    assert [c.name for c in again] == ["F", "material"]
    assert all(torch.equal(u.float(), w) for u, w in zip(both.parameters(), again.parameters()))
    s = sim()
    with torch.no_grad():
        assert torch.equal(s.rollout(p, 30, both).final.x, s.rollout(p, 30, load_controls(str(tmp_path))).final.x)
    (tmp_path / "bad.pt").write_bytes(b"nonsense")
    with pytest.raises(ValueError, match="cannot be read"):
        load_controls(str(tmp_path / "bad.pt"))


# ------------------------------------------------------------------------------------------------ docs and configs


def test_readme_extending_example_runs():
    import re

    text = (ROOT / "README.md").read_text()
    section = text.split("## Extending mpmtorch", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    ns: dict = {}
    exec(compile(blocks[1], "README.md", "exec"), ns)  # the usage block
    assert bool(torch.isfinite(ns["final"].x).all())
    file_src = (ROOT / "mpmtorch" / "physics" / "materials_stvk.py").read_text()
    assert "class StVenantKirchhoff(Material):" in blocks[0] and "class StVenantKirchhoff(Material):" in file_src


def test_stvk_config_and_fcontrol_every_instantiate():
    from hydra.utils import instantiate

    from hydra import compose, initialize_config_dir

    from mpmtorch.app import build
    from mpmtorch.app.config import register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "mpmtorch" / "configs"), version_base="1.3"):
        cfg = compose(config_name="morph", overrides=["material=stvk"])
    assert isinstance(build.make_material(cfg.material), StVenantKirchhoff)
    make = instantiate({"_target_": "mpmtorch.control.FControl.every", "_partial_": True, "stride": 10,
                        "mode": "multiply", "requires_grad": False})
    c = make(steps=30, n=4)
    assert isinstance(c, FControl) and c.steps == [0, 10, 20] and c.mode == "multiply"
