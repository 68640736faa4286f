"""The simulator at the extremes: stiff and soft materials at the CFL time step, nearly incompressible materials,
inverted and singular deformation gradients, nearly empty grids, particles thrown at and through the walls, a dt
above the CFL limit, a diverging rollout, and the float32 drift against float64."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from mpmtorch import (ControlSchedule, FixedCorotated, Fluid, Grid, NeoHookean, NonFiniteError, OutOfDomainError, Particles,
                      SimulationError, Simulator, StabilityWarning, Walls, kirchhoff_stress, lame_parameters)
from mpmtorch.ops.stencil import margins

GRID = Grid.square(16)
f64 = torch.float64


pytestmark = pytest.mark.usefixtures("one_thread")


def disk(n: int, center=(0.5, 0.5), radius: float = 0.2, seed: int = 0, dtype=f64) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    th = 2 * math.pi * torch.rand(n, dtype=f64, generator=gen)
    r = radius * torch.rand(n, dtype=f64, generator=gen).sqrt()
    return torch.stack([center[0] + r * th.cos(), center[1] + r * th.sin()], 1).to(dtype)


def body(x: torch.Tensor, E: float = 1e3, nu: float = 0.3, v=None, material: int = 0) -> Particles:
    p = Particles.uniform(x, 1.0, GRID.dx ** 2 / 4, E, nu, material)
    if v is not None:
        p.v = torch.as_tensor(v, dtype=x.dtype).expand(p.n, 2).clone()
    return p


def finite(state) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in state.tensors().values())


def inside(x: torch.Tensor, grid: Grid = GRID, order: int = 2) -> bool:
    lo, hi = margins(order)
    xi = x / grid.dx
    return bool(((xi >= lo) & (xi < grid.res[0] - hi)).all())


# ------------------------------------------------------------------------------------------------ stiffness


@pytest.mark.parametrize("E", [1e1, 1e2, 1e4, 1e6])
def test_stiffness_range_at_cfl_dt_stays_finite(E):
    """A disk thrown at the floor under gravity, dt = sim.stable_dt, 1000 steps (no_grad)."""
    p = body(disk(100), E=E, v=(0.3, -1.0))
    sim = Simulator(GRID, gravity=(0, -9.8))
    sim.dt = sim.stable_dt(p)
    with torch.no_grad():
        s = sim.rollout(p, 1000).final
    assert finite(s) and inside(s.x)
    assert s.x.grad_fn is None


@pytest.mark.parametrize("nu", [0.49, 0.499])
@pytest.mark.parametrize("E", [1e2, 1e4])
def test_nearly_incompressible_at_cfl_dt_stays_finite(E, nu):
    p = body(disk(100), E=E, nu=nu, v=(0.3, -1.0))
    sim = Simulator(GRID, gravity=(0, -9.8))
    sim.dt = sim.stable_dt(p)
    with torch.no_grad():
        s = sim.rollout(p, 1000).final
    assert finite(s) and inside(s.x)
    J = torch.linalg.det(s.F)
    assert float((J - 1).abs().max()) < 0.2  # nearly incompressible indeed


# ------------------------------------------------------------------------------------------------ singular F


def degenerate_F(dtype) -> torch.Tensor:
    """Inverted, nearly singular, exactly singular and the one F where the closest rotation is undefined."""
    c, s = math.cos(0.7), math.sin(0.7)
    Fs = [
        [[1.0, 0.0], [0.0, -1.0]],  # reflection, J = -1
        [[-0.9, 0.2], [0.1, 0.8]],  # inverted, J < 0
        [[1.0, 0.0], [0.0, 1e-12]],  # J = 1e-12
        [[c * 1e-7, -s], [s * 1e-7, c]],  # a rotation with one axis squashed to 1e-7
        [[0.0, 0.0], [0.0, 0.0]],  # J = 0, F = 0
        [[1.0, 2.0], [0.5, 1.0]],  # J = 0, rank 1
        [[0.5, 0.3], [0.3, -0.5]],  # [[a, b], [b, -a]]: R undefined
        [[-1.0, 0.0], [0.0, -1.0]],  # rotation by pi: a = -2, b = 0
    ]
    return torch.tensor(Fs, dtype=dtype)


# Entries of degenerate_F with F00 + F11 = F10 - F01 = 0 (the closest rotation is undefined there).
ROTATION_UNDEFINED = (0, 4, 6)


def stress_and_grads(F: torch.Tensor, backend: str):
    n = F.shape[0]
    mu, lam = (t.to(F.dtype) for t in lame_parameters(torch.full((n,), 1e3, dtype=f64),
                                                       torch.full((n,), 0.3, dtype=f64)))
    F, mu, lam = (t.clone().requires_grad_() for t in (F, mu, lam))
    tau = kirchhoff_stress(F, mu, lam, torch.zeros(n, dtype=torch.int32), backend=backend)
    tau.square().sum().backward()
    return tau, (F.grad, mu.grad, lam.grad)


@pytest.mark.parametrize("backend", ["compiled", "reference"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
def test_fixed_corotated_finite_for_inverted_and_singular_F(backend, dtype):
    F = degenerate_F(dtype)
    tau, grads = stress_and_grads(F, backend)
    assert bool(torch.isfinite(tau).all())
    for g in grads:
        assert bool(torch.isfinite(g).all())


def test_reference_stress_gradient_where_rotation_undefined():
    _, grads = stress_and_grads(degenerate_F(f64)[list(ROTATION_UNDEFINED)], "reference")
    assert all(bool(torch.isfinite(g).all()) for g in grads)


@pytest.mark.parametrize("backend", ["compiled", "reference"])
def test_fixed_corotated_rollout_from_degenerate_F_stays_finite(backend):
    x = disk(64)
    F0 = degenerate_F(f64)
    p = body(x)
    p.F = F0[torch.arange(p.n) % F0.shape[0]].clone()
    sim = Simulator(GRID, gravity=(0, -9.8), backend=backend)
    sim.dt = 0.5 * sim.stable_dt(p)
    xg = x.clone().requires_grad_()
    p.x = xg
    s = sim.rollout(p, 100).final
    assert finite(s)
    (s.x.sum() + s.F.sum()).backward()
    assert bool(torch.isfinite(xg.grad).all())


@pytest.mark.parametrize("backend", ["compiled", "reference"])
def test_neo_hookean_rejects_inverted_F_naming_J(backend):
    F = degenerate_F(f64)[:2].contiguous()  # J = -1 and J < 0
    mu = torch.ones(2, dtype=f64)
    with pytest.raises(ValueError, match=r"neo-Hookean.*J = det F <= 0"):
        kirchhoff_stress(F, mu, mu, torch.ones(2, dtype=torch.int32), backend=backend)
    # In a rollout the error names the step (here the first) and says what J is.
    p = body(disk(16), material=0)
    p.F = F[torch.arange(p.n) % 2].clone()
    sim = Simulator(GRID, [NeoHookean()], dt=1e-4, backend=backend)
    with pytest.raises(SimulationError, match=r"step 0: .*neo-Hookean.*J") as info:
        sim.rollout(p, 10)
    assert info.value.step == 0 and info.value.quantity == "F"


# ------------------------------------------------------------------------------------------------ sparse grids


@pytest.mark.parametrize("backend", ["compiled", "reference"])
@pytest.mark.parametrize("positions", [[[0.5, 0.5]], [[0.2, 0.3], [0.8, 0.7]]], ids=["one", "two_far_apart"])
def test_nearly_empty_grid_stays_finite(backend, positions):
    """A lone particle and two particles 10 cells apart: every node carries one particle's mass, so each particle is
    a stress-free point mass falling under gravity (x_n = x0 + n dt v0 + dt^2 g n (n + 1) / 2 as in test_physics)."""
    x = torch.tensor(positions, dtype=f64)
    v0 = torch.tensor([0.4, 1.0], dtype=f64)
    p = body(x, E=1e3, v=v0)
    p.F = torch.tensor([[1.05, 0.02], [0.0, 0.97]], dtype=f64).expand(p.n, 2, 2).clone()
    n, dt, g = 300, 1e-3, torch.tensor([0.0, -9.8], dtype=f64)
    sim = Simulator(GRID, dt=dt, gravity=(0, -9.8), walls=Walls.none(), backend=backend)
    s = sim.rollout(p, n).final
    assert finite(s) and inside(s.x)
    # A lone particle's own stress only moves momentum among its own nodes: the centre of mass falls freely.
    exact = x + n * dt * v0 + dt * dt * g * n * (n + 1) / 2
    assert float((s.x - exact).abs().max()) < 1e-12


# ------------------------------------------------------------------------------------------------ walls


@pytest.mark.parametrize("backend", ["compiled", "reference"])
@pytest.mark.parametrize("walls", ["none", "slip", "sticky"])
def test_huge_velocity_into_wall_clamped_inside(backend, walls):
    p = body(disk(64), v=(-1e3, 200.0))
    w = Walls.none() if walls == "none" else Walls.all(walls, 3)
    sim = Simulator(GRID, dt=1e-4, walls=w, backend=backend, dt_policy="ignore", out_of_domain="clamp")
    s = sim.rollout(p, 50).final
    assert finite(s) and inside(s.x)


@pytest.mark.parametrize("backend", ["compiled", "reference"])
def test_out_of_domain_error_names_the_step(backend):
    p = body(disk(64), v=(-50.0, 0.0))
    sim = Simulator(GRID, dt=5e-4, walls=Walls.none(), backend=backend, dt_policy="ignore", out_of_domain="error")
    with pytest.raises(OutOfDomainError, match=r"step \d+: particle \d+ left the grid") as info:
        sim.rollout(p, 100)
    err = info.value
    assert f"step {err.step}:" in str(err) and err.quantity == "x"
    # The step it names is the one that moved a particle out, and last_good_state (its input) is inside.
    assert inside(err.last_good_state.x)
    before = sim.rollout(p, err.step).final
    assert torch.equal(before.x, err.last_good_state.x)
    # The error is raised at the same step under autograd and with checkpointing.
    p.x = p.x.clone().requires_grad_()
    with pytest.raises(OutOfDomainError) as info2:
        sim.rollout(p, 100, checkpoint_every=7)
    assert info2.value.step == err.step


def test_particles_outside_at_start_are_reported():
    p = body(torch.tensor([[0.5, 0.5], [0.01, 0.5]], dtype=f64))
    with pytest.raises(OutOfDomainError, match="step 0"):
        Simulator(GRID, dt=1e-4, out_of_domain="error").rollout(p, 5)


# ------------------------------------------------------------------------------------------------ dt


def test_dt_above_cfl_is_reported():
    """The guard's limit is dx / (c + |v|max) (CFL number 1); stable_dt's default (0.5) is below it."""
    p = body(disk(64), E=1e4, v=(1.0, 0.0))
    limit = Simulator(GRID).stable_dt(p, cfl=1.0)
    with pytest.warns(StabilityWarning, match="exceeds the CFL"):
        Simulator(GRID, dt=1.5 * limit, dt_policy="warn").rollout(p, 1)
    with pytest.raises(ValueError, match="exceeds the CFL"):
        Simulator(GRID, dt=1.5 * limit, dt_policy="error").rollout(p, 1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Simulator(GRID, dt=1.5 * limit, dt_policy="ignore").rollout(p, 1)
        Simulator(GRID, dt=0.9 * limit, dt_policy="error").rollout(p, 1)
        sim = Simulator(GRID, dt_policy="error")
        sim.dt = sim.stable_dt(p)
        sim.rollout(p, 1)


@pytest.mark.parametrize("backend", ["compiled", "reference"])
@pytest.mark.parametrize("material", ["fixed_corotated", "fluid"])
@pytest.mark.parametrize("grad", [False, True], ids=["no_grad", "checkpointed"])
def test_diverging_rollout_raises_non_finite_error(backend, material, grad):
    gen = torch.Generator().manual_seed(0)
    p = body(disk(100))
    p.F = torch.eye(2, dtype=f64) + 0.02 * torch.randn(p.n, 2, 2, dtype=f64, generator=gen)
    mat = FixedCorotated() if material == "fixed_corotated" else Fluid()
    sim = Simulator(GRID, [mat], dt=50 * Simulator(GRID).stable_dt(p), backend=backend, dt_policy="ignore")
    if grad:
        p.x = p.x.clone().requires_grad_()
    with torch.set_grad_enabled(grad), pytest.raises(NonFiniteError) as info:
        sim.rollout(p, 1000, checkpoint_every=7 if grad else 0)
    err = info.value
    assert 0 < err.step < 1000 and f"step {err.step}:" in str(err)
    assert err.quantity in ("x", "v", "C", "F") and "non-finite" in str(err)
    assert err.last_good_state is not None and finite(err.last_good_state)
    assert err.last_good_state.x.grad_fn is None


# ------------------------------------------------------------------------------------------------ precision


def test_float32_drift_against_float64():
    """1000 steps of a disk bouncing on the floor, float32 vs float64 from the same initial state. Measured on CPU:
    max position difference ~1e-5 of the domain (F ~4e-5); the bound 2e-4 leaves a 20x margin."""
    x = disk(100)
    out = {}
    for dtype in (torch.float32, f64):
        p = body(x.to(dtype), v=(0.3, -1.0))
        sim = Simulator(GRID, gravity=(0, -9.8))
        sim.dt = 0.5 * Simulator(GRID).stable_dt(body(x))
        with torch.no_grad():
            out[dtype] = sim.rollout(p, 1000).final
    dx = float((out[torch.float32].x.double() - out[f64].x).abs().max())
    dF = float((out[torch.float32].F.double() - out[f64].F).abs().max())
    size = GRID.upper[0] - GRID.origin[0]
    print(f"float32 vs float64 after 1000 steps: max |dx| = {dx:.3e} ({dx / size:.2e} of the domain), "
          f"max |dF| = {dF:.3e}")
    assert dx < 2e-4 * size
    assert dF < 2e-3


def test_min_J_guard_names_a_crushed_particle():
    x = disk(64)
    p = body(x)
    sim = Simulator(GRID, min_J=1e-3)
    sim.dt = 0.5 * sim.stable_dt(p)
    crush = ControlSchedule({0: torch.zeros(p.n, 2, 2, dtype=f64)}, "set")  # F = 0: J = 0 at once
    with pytest.raises(NonFiniteError, match=r"crushed to J") as err:
        sim.rollout(p, 5, crush)
    assert err.value.step == 0 and err.value.quantity == "F"
    assert Simulator(GRID).min_J == 0.0  # off by default: no per-step reduction
