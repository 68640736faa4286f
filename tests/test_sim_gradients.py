"""Gradients of whole rollouts, in float64: backward vs central finite differences of directional derivatives, the
compiled rollout vs the reference (pure-torch autograd) rollout, checkpointed vs plain, torch-defined stresses, and a
scene with every material.

The scene: a 16-cell grid, an elastic disk of 80 particles away from the walls (slip walls are not differentiable
where a node's velocity changes sign), gravity on, 60 steps at dt = 5e-4 (CFL estimate 1.2e-3). The loss weights
x, F and v of the final state with fixed random weights. A directional derivative <grad, d> along a random d is
compared with (L(p + h d) - L(p - h d)) / 2h; h is chosen per input so truncation (O(h^2), plus O(h) where a particle
crosses a B-spline knot) and round-off (~1e-16 |L| / h) both stay far below the 1e-6 tolerance.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from mpmtorch import (ControlSchedule, FixedCorotated, Fluid, Grid, NeoHookean, Particles, Simulator, Snow,
                      TorchStress)
from mpmtorch.ops import reference

GRID = Grid.square(16)
N, T, DT = 80, 60, 5e-4
CONTROL_STEPS = (0, 20, 40)
FD_TOL = 1e-6
MATCH_TOL = 1e-10
f64 = torch.float64


pytestmark = pytest.mark.usefixtures("one_thread")


def disk(n: int, center, radius: float, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    th = 2 * math.pi * torch.rand(n, dtype=f64, generator=gen)
    r = radius * torch.rand(n, dtype=f64, generator=gen).sqrt()
    return torch.stack([center[0] + r * th.cos(), center[1] + r * th.sin()], 1)


def per_particle(value, n: int) -> torch.Tensor:
    """A scalar (float or 0-d tensor, possibly requiring grad) broadcast to [n], or an [n] tensor as is."""
    t = torch.as_tensor(value, dtype=f64)
    return t.expand(n) if t.dim() == 0 else t


class Scene:
    """Initial state, loss weights and random directions of the gradient checks."""

    def __init__(self, n: int = N, seed: int = 0):
        gen = torch.Generator().manual_seed(seed + 100)
        self.x0 = disk(n, (0.5, 0.55), 0.18, seed)
        self.v0 = 0.3 * torch.randn(n, 2, dtype=f64, generator=gen) + torch.tensor([0.2, 0.5], dtype=f64)
        self.wx = torch.randn(n, 2, dtype=f64, generator=gen)
        self.wv = torch.randn(n, 2, dtype=f64, generator=gen)
        self.wF = torch.randn(n, 2, 2, dtype=f64, generator=gen)
        self.gen = gen
        self.n = n

    def particles(self, x=None, v=None, E=500.0, nu=0.3, material=None) -> Particles:
        x = self.x0 if x is None else x
        p = Particles.uniform(x, 1.0, GRID.dx ** 2 / 4, 1.0, 0.3)
        p.E, p.nu = per_particle(E, self.n), per_particle(nu, self.n)
        p.v = self.v0 if v is None else v
        if material is not None:
            p.material = material
        return p

    def loss(self, s) -> torch.Tensor:
        return (self.wx * s.x).sum() + 0.1 * (self.wF * s.F).sum() + 0.01 * (self.wv * s.v).sum()

    def randn(self, *shape) -> torch.Tensor:
        return torch.randn(*shape, dtype=f64, generator=self.gen)


def simulator(backend="compiled", materials=None, **kw) -> Simulator:
    return Simulator(GRID, materials or [FixedCorotated()], dt=DT, gravity=(0.0, -9.8), backend=backend, **kw)


def check_directional(f, base: torch.Tensor, grad: torch.Tensor, direction: torch.Tensor, h: float,
                      what: str) -> float:
    """Relative error of <grad, d> against the central difference of f along d."""
    analytic = float((grad * direction).sum())
    with torch.no_grad():
        fd = (float(f(base + h * direction)) - float(f(base - h * direction))) / (2 * h)
    err = abs(analytic - fd) / max(abs(analytic), abs(fd), 1e-300)
    print(f"{what}: backward {analytic:.12e}  fd {fd:.12e}  rel err {err:.2e}")
    assert err <= FD_TOL, f"{what}: backward {analytic} vs finite difference {fd}: rel err {err:.2e}"
    assert abs(analytic) > 1e-8, f"{what}: vanishing derivative, the check would be vacuous"
    return err


# ------------------------------------------------------------------------------------------------ FD checks


@pytest.mark.parametrize("backend", ["compiled", "reference"])
def test_gradient_initial_positions_and_velocities(backend):
    sc = Scene()
    sim = simulator(backend)
    x = sc.x0.clone().requires_grad_()
    v = sc.v0.clone().requires_grad_()
    loss = sc.loss(sim.rollout(sc.particles(x, v), T).final)
    loss.backward()
    check_directional(lambda xx: sc.loss(sim.rollout(sc.particles(xx, sc.v0), T).final), sc.x0, x.grad,
                      sc.randn(N, 2), 1e-6, f"{backend} d/dx0")
    check_directional(lambda vv: sc.loss(sim.rollout(sc.particles(sc.x0, vv), T).final), sc.v0, v.grad,
                      sc.randn(N, 2), 1e-4, f"{backend} d/dv0")


def base_controls(mode: str, sc: Scene) -> dict[int, torch.Tensor]:
    eye = torch.eye(2, dtype=f64)
    if mode == "add":
        return {t: 0.02 * sc.randn(N, 2, 2) for t in CONTROL_STEPS}
    return {t: eye + 0.02 * sc.randn(N, 2, 2) for t in CONTROL_STEPS}


@pytest.mark.parametrize("mode", ["add", "multiply", "set"])
def test_gradient_controls(mode):
    sc = Scene()
    sim = simulator()
    base = base_controls(mode, sc)
    U = {t: u.clone().requires_grad_() for t, u in base.items()}
    loss = sc.loss(sim.rollout(sc.particles(), T, controls=ControlSchedule(U, mode)).final)
    loss.backward()
    for t in CONTROL_STEPS:
        assert float(U[t].grad.abs().max()) > 0, f"no gradient reaches the control at step {t}"
    stacked = torch.stack([base[t] for t in CONTROL_STEPS])
    grad = torch.stack([U[t].grad for t in CONTROL_STEPS])

    def f(us):
        return sc.loss(sim.rollout(sc.particles(), T, controls=ControlSchedule(dict(zip(CONTROL_STEPS, us)),
                                                                             mode)).final)

    check_directional(f, stacked, grad, sc.randn(*stacked.shape), 1e-6, f"{mode} d/dU")


@pytest.mark.parametrize("name", ["E", "nu"])
def test_gradient_material_parameters(name):
    """Scalar E and nu broadcast to every particle (Particles.E = E.expand(N)) get exact gradients."""
    sc = Scene()
    sim = simulator()
    values = {"E": torch.tensor(500.0, dtype=f64), "nu": torch.tensor(0.3, dtype=f64)}
    leaf = values[name].clone().requires_grad_()
    loss = sc.loss(sim.rollout(sc.particles(**{**values, name: leaf}), T).final)
    loss.backward()

    def f(val):
        return sc.loss(sim.rollout(sc.particles(**{**values, name: val}), T).final)

    h = {"E": 1e-2, "nu": 1e-5}[name]
    check_directional(f, values[name], leaf.grad, torch.tensor(1.0, dtype=f64), h, f"d/d{name}")


def test_gradient_per_particle_E():
    sc = Scene()
    sim = simulator()
    E0 = 500.0 * (1 + 0.2 * torch.rand(N, dtype=f64, generator=sc.gen))
    E = E0.clone().requires_grad_()
    sc.loss(sim.rollout(sc.particles(E=E), T).final).backward()
    # dL/dE is ~1e-7 per particle: h = 0.1 Pa (2e-4 relative) keeps round-off (~1e-15 / h) below the tolerance.
    check_directional(lambda e: sc.loss(sim.rollout(sc.particles(E=e), T).final), E0, E.grad, sc.randn(N), 0.1,
                      "d/dE[p]")


# ------------------------------------------------------------------------------------------------ torch stress


class ScaledCorotated(nn.Module):
    """A learnable scalar times the fixed-corotated Kirchhoff stress, computed in torch."""

    def __init__(self, scale: float = 1.0):
        super().__init__()
        self.scale = nn.Parameter(torch.tensor(scale, dtype=f64))

    def forward(self, F, mu, lam):
        ids = torch.zeros(F.shape[0], dtype=torch.int32, device=F.device)
        return self.scale * reference.kirchhoff_stress(F, mu, lam, ids)


class InvariantMLP(nn.Module):
    """tau = a mu (F F^T - I) + b lam J (J - 1) I with (a, b) = 1 + 0.3 MLP(I1 - 2, J - 1)."""

    def __init__(self, seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        self.net = nn.Sequential(nn.Linear(2, 8), nn.Tanh(), nn.Linear(8, 2)).to(f64)

    def forward(self, F, mu, lam):
        J = F[:, 0, 0] * F[:, 1, 1] - F[:, 0, 1] * F[:, 1, 0]
        I1 = F.square().sum((1, 2))
        a, b = (1 + 0.3 * self.net(torch.stack([I1 - 2, J - 1], -1))).unbind(-1)
        eye = torch.eye(2, dtype=F.dtype, device=F.device)
        return (a * mu)[:, None, None] * (F @ F.transpose(1, 2) - eye) + (b * lam * J * (J - 1))[:, None, None] * eye


def param_vector(m: nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in m.parameters()])


def set_params(m: nn.Module, vec: torch.Tensor) -> None:
    i = 0
    with torch.no_grad():
        for p in m.parameters():
            p.copy_(vec[i:i + p.numel()].reshape(p.shape))
            i += p.numel()


def test_torch_stress_matches_builtin_fixed_corotated():
    """TorchStress(scale 1 x the reference fixed-corotated) reproduces the compiled material and its gradients."""
    sc = Scene()
    out = {}
    for key, mat in (("builtin", FixedCorotated()), ("torch", TorchStress(ScaledCorotated(1.0)))):
        x = sc.x0.clone().requires_grad_()
        s = simulator(materials=[mat]).rollout(sc.particles(x), T).final
        sc.loss(s).backward()
        out[key] = (s.x.detach(), x.grad)
    for a, b in zip(out["builtin"], out["torch"]):
        assert float((a - b).abs().max()) <= MATCH_TOL * float(a.abs().max())


@pytest.mark.parametrize("module", ["scaled", "mlp"])
def test_torch_stress_parameter_gradients(module):
    sc = Scene()
    net = ScaledCorotated(1.3) if module == "scaled" else InvariantMLP()
    sim = simulator(materials=[TorchStress(net)])
    assert {id(p) for p in net.parameters()} <= {id(p) for p in sim.parameters()}
    loss = sc.loss(sim.rollout(sc.particles(), T).final)
    loss.backward()
    grad = torch.cat([p.grad.reshape(-1) for p in net.parameters()])
    base = param_vector(net)

    def f(vec):
        set_params(net, vec)
        try:
            return sc.loss(sim.rollout(sc.particles(), T).final)
        finally:
            set_params(net, base)

    d = sc.randn(base.numel())
    check_directional(f, base, grad, d, 1e-4, f"{module} d/dtheta")


# ------------------------------------------------------------------------------------------------ cross checks


def multiply_controls(n: int, requires_grad: bool = True) -> dict[int, torch.Tensor]:
    gen = torch.Generator().manual_seed(7)
    eye = torch.eye(2, dtype=f64)
    return {t: (eye + 0.02 * torch.randn(n, 2, 2, dtype=f64, generator=gen)).requires_grad_(requires_grad)
            for t in CONTROL_STEPS}


def rollout_with_grads(sim: Simulator, sc: Scene, checkpoint_every: int = 0, materials_ids=None, keep=(10, 35)):
    """Final state, kept states and the gradients w.r.t. x0, v0, E, nu and multiply-controls at CONTROL_STEPS."""
    x = sc.x0.clone().requires_grad_()
    v = sc.v0.clone().requires_grad_()
    E = torch.tensor(500.0, dtype=f64, requires_grad=True)
    nu = torch.tensor(0.3, dtype=f64, requires_grad=True)
    U = multiply_controls(sc.n)
    out = sim.rollout(sc.particles(x, v, E=E, nu=nu, material=materials_ids), T,
                      controls=ControlSchedule(U, "multiply"), checkpoint_every=checkpoint_every, keep=keep)
    sc.loss(out.final).backward()
    states = {k: s.detach() for k, s in out.states.items()}
    return out.final.detach(), states, {"x": x.grad, "v": v.grad, "E": E.grad, "nu": nu.grad,
                                        **{f"U{t}": U[t].grad for t in CONTROL_STEPS}}


def assert_match(a: torch.Tensor, b: torch.Tensor, tol: float, what: str) -> None:
    scale = max(float(a.abs().max()), 1e-300)
    err = float((a - b).abs().max()) / scale
    assert err <= tol, f"{what}: relative max difference {err:.2e} > {tol:.0e}"


def test_compiled_matches_reference_rollout():
    sc = Scene()
    fc, sc_c, gc = rollout_with_grads(simulator("compiled"), sc)
    fr, sc_r, gr = rollout_with_grads(simulator("reference"), sc)
    for name in ("x", "v", "C", "F"):
        assert_match(getattr(fr, name), getattr(fc, name), MATCH_TOL, f"final {name}")
        for k in sc_r:
            assert_match(getattr(sc_r[k], name), getattr(sc_c[k], name), MATCH_TOL, f"state {k} {name}")
    for k in gr:
        assert_match(gr[k], gc[k], MATCH_TOL, f"grad {k}")


def four_materials(sc: Scene) -> torch.Tensor:
    """Material id by quadrant of the disk: 0 fixed-corotated, 1 neo-Hookean, 2 fluid, 3 snow."""
    d = sc.x0 - torch.tensor([0.5, 0.55], dtype=f64)
    return ((d[:, 0] > 0).long() + 2 * (d[:, 1] > 0).long())


@pytest.mark.parametrize("scene", ["elastic", "all_materials"])
def test_checkpointing_gives_the_same_gradients(scene):
    sc = Scene()
    if scene == "elastic":
        sim, ids = simulator(), None
    else:
        sim, ids = simulator(materials=[FixedCorotated(), NeoHookean(), Fluid(), Snow()]), four_materials(sc)
    f0, s0, g0 = rollout_with_grads(sim, sc, 0, ids)
    f7, s7, g7 = rollout_with_grads(sim, sc, 7, ids)
    for name in ("x", "v", "C", "F"):
        assert torch.equal(getattr(f0, name), getattr(f7, name))
    assert s0.keys() == s7.keys() == {10, 35}
    for k in g0:
        assert_match(g0[k], g7[k], 1e-13, f"grad {k}")


def test_all_materials_in_one_scene():
    """Fixed-corotated, neo-Hookean, fluid and snow (plus a torch stress) side by side: finite, non-zero gradients
    for every input, the same on both backends, and a finite-difference check through all of them."""
    sc = Scene(n=120, seed=3)
    ids = four_materials(sc)
    ids[::10] = 4  # a few particles of a torch-defined material
    materials = [FixedCorotated(), NeoHookean(), Fluid(), Snow(), TorchStress(ScaledCorotated(0.8))]
    res = {}
    for backend in ("compiled", "reference"):
        sim = simulator(backend, materials=materials)
        final, _, grads = rollout_with_grads(sim, sc, 0, ids, keep=())
        assert final.Jp is not None and bool((final.Jp != 1).any()), "snow never yielded: plasticity untested"
        for k, g in grads.items():
            assert g is not None and bool(torch.isfinite(g).all()), k
            assert float(g.abs().max()) > 0, k
        res[backend] = (final, grads)
    for name in ("x", "v", "C", "F", "Jp"):
        assert_match(getattr(res["reference"][0], name), getattr(res["compiled"][0], name), MATCH_TOL, name)
    for k in res["reference"][1]:
        assert_match(res["reference"][1][k], res["compiled"][1][k], MATCH_TOL, f"grad {k}")
    sim = simulator(materials=materials)
    controls = ControlSchedule(multiply_controls(sc.n, requires_grad=False), "multiply")
    check_directional(lambda xx: sc.loss(sim.rollout(sc.particles(xx, material=ids), T, controls=controls).final),
                      sc.x0, res["compiled"][1]["x"], sc.randn(sc.n, 2), 1e-6, "all materials d/dx0")
