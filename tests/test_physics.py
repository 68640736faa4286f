"""Physics of the simulator: rest, free fall, conservation of mass and (angular) momentum, frame indifference of
the stress, dissipation under drag, and contact with a slip floor.

Derivations used below (MLS-MPM, Hu et al. 2018, quadratic B-spline, D = dx^2/4 I; cubic D = dx^2/3 I):

* Free fall. For a stress-free body with uniform velocity V and C = 0, P2G gives grid momentum m_i V, the grid update
  v_i = V + dt g on every node with mass (walls off), and G2P returns v' = V + dt g (partition of unity) and C' = 0
  (sum_i w_ip (x_i - x_p) = 0). Symplectic Euler then gives v_n = v_0 + n dt g and
  x_n = x_0 + dt sum_{k=1..n} v_k = x_0 + n dt v_0 + dt^2 g n (n + 1) / 2 exactly (the continuous
  x_0 + v_0 t + g t^2 / 2 at t = n dt, plus the first-order term dt^2 g n / 2).
* Angular momentum. With D_p = sum_i w_ip (x_i - x_p)(x_i - x_p)^T, the grid angular momentum after P2G is
  sum_p m_p x_p x v_p + eps : (A_p D_p), A_p = m_p C_p - dt V_p D^-1 tau_p; tau_p is symmetric, so only m_p C_p
  contributes. G2P maps the grid angular momentum back to the same expression, and x' = x + dt v' leaves x x v
  unchanged. So L = sum_p m_p (x_p x v_p) + sum_p m_p (dx^2/4) (C_10 - C_01) is conserved to round-off (walls off,
  no gravity); without the C term it is not.
"""

from __future__ import annotations

import math

import pytest
import torch

from mpmtorch import (FixedCorotated, Fluid, Grid, NeoHookean, Particles, Simulator, Snow, Walls, kirchhoff_stress,
                      lame_parameters, p2g, p2g_mass)

from conftest import DTYPES

BACKENDS = ["compiled", "reference"]


pytestmark = pytest.mark.usefixtures("one_thread")


def disk(n: int, center, radius: float, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    """[n, 2] positions uniform in a disk."""
    gen = torch.Generator().manual_seed(seed)
    th = 2 * math.pi * torch.rand(n, dtype=torch.float64, generator=gen)
    r = radius * torch.rand(n, dtype=torch.float64, generator=gen).sqrt()
    return torch.stack([center[0] + r * th.cos(), center[1] + r * th.sin()], 1).to(dtype)


def randomized_body(grid: Grid, n: int = 200, seed: int = 1, E: float = 1e3) -> Particles:
    """An elastic disk with random velocities, F near I and random C (APIC)."""
    gen = torch.Generator().manual_seed(seed)
    p = Particles.uniform(disk(n, (0.5, 0.5), 0.12, seed), 1.0, grid.dx ** 2 / 4, E, 0.3)
    p.mass = p.mass * (0.5 + torch.rand(n, dtype=torch.float64, generator=gen))  # unequal masses
    p.v = 0.3 * torch.randn(n, 2, dtype=torch.float64, generator=gen)
    p.F = torch.eye(2, dtype=torch.float64) + 0.05 * torch.randn(n, 2, 2, dtype=torch.float64, generator=gen)
    p.C = 0.5 * torch.randn(n, 2, 2, dtype=torch.float64, generator=gen)
    return p


def angular_momentum(p: Particles, s, dx: float, order: int = 2, apic: bool = True) -> float:
    m = p.mass
    L = (m * (s.x[:, 0] * s.v[:, 1] - s.x[:, 1] * s.v[:, 0])).sum()
    if apic:
        inertia = dx * dx / (4.0 if order == 2 else 3.0)
        L = L + (m * inertia * (s.C[:, 1, 0] - s.C[:, 0, 1])).sum()
    return float(L)


# ------------------------------------------------------------------------------------------------ rest


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
def test_body_at_rest_stays_at_rest(device, backend, dtype):
    """No gravity, v = 0, F = I: every built-in material has zero stress, so nothing moves, bit for bit."""
    grid = Grid.square(16)
    parts = []
    for k in range(4):
        parts.append(Particles.uniform(disk(40, (0.3 + 0.4 * (k % 2), 0.3 + 0.4 * (k // 2)), 0.12, k, dtype),
                                       1.0, grid.dx ** 2 / 4, 1e3, 0.3, material=k))
    p = parts[0].cat(parts[1]).cat(parts[2]).cat(parts[3])
    p = Particles(**{k: (getattr(p, k).to(device) if getattr(p, k) is not None else None)
                     for k in ("x", "mass", "vol", "E", "nu", "material", "v", "F", "C")})
    sim = Simulator(grid, [FixedCorotated(), NeoHookean(), Fluid(), Snow()], dt=5e-4, backend=backend)
    s = sim.rollout(p, 20).final
    assert torch.equal(s.x, p.x)
    assert torch.equal(s.v, torch.zeros_like(s.v))
    assert torch.equal(s.C, torch.zeros_like(s.C))
    assert torch.equal(s.F, torch.eye(2, dtype=dtype, device=device).expand_as(s.F))
    assert torch.equal(s.Jp, torch.ones_like(s.Jp))


# ------------------------------------------------------------------------------------------------ free fall


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
def test_stress_free_free_fall_is_exact(device, backend, dtype):
    """E = 0 (mu = lam = 0), walls off: x_n = x_0 + n dt v_0 + dt^2 g n (n + 1) / 2 to round-off."""
    grid = Grid.square(32)
    n_steps, dt = 60, 1e-3
    gravity = (0.5, -9.8)
    x0 = disk(200, (0.5, 0.6), 0.12, dtype=dtype).to(device)
    p = Particles.uniform(x0, 1.0, grid.dx ** 2 / 4, 0.0, 0.3)
    v0 = torch.tensor([0.3, -0.2], dtype=dtype, device=device)
    p.v = v0.expand(p.n, 2).clone()
    sim = Simulator(grid, dt=dt, gravity=gravity, walls=Walls.none(), backend=backend)
    s = sim.rollout(p, n_steps).final
    g = torch.tensor(gravity, dtype=torch.float64, device=device)
    n = n_steps
    x_exact = x0.double() + n * dt * v0.double() + dt * dt * g * n * (n + 1) / 2
    v_exact = v0.double() + n * dt * g
    tol = {torch.float64: 1e-13, torch.float32: 2e-6}[dtype]
    assert float((s.x.double() - x_exact).abs().max()) <= tol
    assert float((s.v.double() - v_exact).abs().max()) <= tol * 100  # |v| ~ 0.6; round-off of n additions
    assert float(s.C.abs().max()) <= tol * 1e3  # C = D^-1 sum w v dpos: round-off times 4/dx^2 ~ 4e3
    assert float((s.F - torch.eye(2, dtype=dtype, device=device)).abs().max()) <= tol * 10
    # The continuous trajectory differs by the symplectic-Euler term dt^2 g n / 2 (a check that the formula is sharp).
    t = n * dt
    x_cont = x0.double() + v0.double() * t + 0.5 * g * t * t
    assert torch.allclose(s.x.double() - x_cont, (0.5 * dt * dt * n * g).expand_as(x_cont), atol=tol, rtol=0)


# ------------------------------------------------------------------------------------------------ conservation


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("order", [2, 3], ids=["quadratic", "cubic"])
def test_total_mass_on_grid_is_exact(device, backend, order):
    """sum of grid mass == sum of particle mass, before and after a rollout (partition of unity)."""
    grid = Grid.square(16)
    p = randomized_body(grid, n=150)
    sim = Simulator(grid, dt=2e-4, gravity=(0, -9.8), order=order, backend=backend)
    s = sim.rollout(p, 30).final
    for state in (sim.initial_state(p), s):
        tau = torch.zeros_like(state.F)
        gm, _ = p2g(state.x.to(device), state.v.to(device), state.C.to(device), tau.to(device), p.mass.to(device),
                    p.vol.to(device), grid.origin, grid.dx, grid.res, order, 2e-4, backend=backend)
        gm2 = p2g_mass(state.x.to(device), p.mass.to(device), grid.origin, grid.dx, grid.res, order, backend=backend)
        total = float(p.mass.sum())
        assert abs(float(gm.sum()) - total) <= 1e-14 * total
        assert abs(float(gm2.sum()) - total) <= 1e-14 * total


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("order", [2, 3], ids=["quadratic", "cubic"])
def test_linear_and_angular_momentum_conserved(device, backend, order):
    """No gravity, no walls, no drag, 50 steps of an elastic body with random v, F and C: P and the APIC angular
    momentum L = sum m (x x v) + sum m (dx^2/4) (C10 - C01) (dx^2/3 for the cubic spline) are conserved."""
    grid = Grid.square(32)
    p = randomized_body(grid)
    p = Particles(**{k: (getattr(p, k).to(device) if getattr(p, k) is not None else None)
                     for k in ("x", "mass", "vol", "E", "nu", "material", "v", "F", "C")})
    # The default threshold (eps^2 x the mean particle mass) drops nothing that round-off would not (the old 1e-9
    # dropped the momentum of nearly empty nodes, a ~1e-10 relative leak: test_physics3d.py).
    sim = Simulator(grid, dt=2e-4, walls=Walls.none(), order=order, backend=backend)
    s0 = sim.initial_state(p)
    s = sim.rollout(p, 50).final
    P0, P1 = (p.mass[:, None] * s0.v).sum(0), (p.mass[:, None] * s.v).sum(0)
    p_scale = float((p.mass[:, None] * s0.v.abs()).sum())
    assert float((P1 - P0).abs().max()) <= 1e-14 * p_scale
    L0, L1 = angular_momentum(p, s0, grid.dx, order), angular_momentum(p, s, grid.dx, order)
    l_scale = float((p.mass * s0.x.norm(dim=1) * s0.v.norm(dim=1)).sum())
    assert abs(L1 - L0) <= 1e-13 * l_scale, (L0, L1)
    # Without the affine term the particle angular momentum is not conserved: the C term is what APIC transfers.
    drift = abs(angular_momentum(p, s, grid.dx, order, apic=False)
                - angular_momentum(p, s0, grid.dx, order, apic=False))
    assert drift > 1e4 * abs(L1 - L0) and drift > 1e-8 * l_scale


# ------------------------------------------------------------------------------------------------ stress


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
def test_rigid_rotation_has_zero_stress(device, backend, dtype):
    gen = torch.Generator().manual_seed(0)
    n = 300
    theta = (torch.rand(n, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
    theta[:4] = torch.tensor([0.0, math.pi / 2, math.pi, -math.pi / 2], dtype=torch.float64)
    c, s = theta.cos(), theta.sin()
    R = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2).to(dtype).to(device).contiguous()
    E = torch.full((n,), 1e4, dtype=torch.float64)
    mu, lam = lame_parameters(E, torch.full((n,), 0.3, dtype=torch.float64))
    mat = (torch.arange(n) % 3).to(torch.int32).to(device)
    tau = kirchhoff_stress(R, mu.to(dtype).to(device), lam.to(dtype).to(device), mat, backend=backend)
    scale = float((mu + lam).max())
    tol = {torch.float64: 1e-13, torch.float32: 1e-5}[dtype]
    assert float(tau.abs().max()) <= tol * scale
    # ... while a stretch of the same size does produce stress (the check is not vacuous).
    stretched = (R * 1.01).contiguous()
    tau_s = kirchhoff_stress(stretched, mu.to(dtype).to(device), lam.to(dtype).to(device), mat, backend=backend)
    assert float(tau_s.flatten(1).norm(dim=1).min()) > 1e-3 * scale


def elastic_energy(p: Particles, F: torch.Tensor) -> float:
    """sum V psi(F), fixed-corotated psi = mu |F - R|^2 + lam/2 (J - 1)^2."""
    a, b = F[:, 0, 0] + F[:, 1, 1], F[:, 1, 0] - F[:, 0, 1]
    r = torch.sqrt(a * a + b * b)
    c, s = a / r, b / r
    R = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)
    J = F[:, 0, 0] * F[:, 1, 1] - F[:, 0, 1] * F[:, 1, 0]
    mu, lam = lame_parameters(p.E, p.nu)
    return float((p.vol * (mu * (F - R).square().sum((1, 2)) + 0.5 * lam * (J - 1) ** 2)).sum())


def total_energy(p: Particles, s) -> float:
    return 0.5 * float((p.mass * s.v.square().sum(1)).sum()) + elastic_energy(p, s.F)


def test_energy_decays_under_drag():
    """A pre-stretched, spinning disk: kinetic + elastic energy decreases monotonically under drag, and faster than
    without drag (MPM's own transfer dissipation is the floor)."""
    grid = Grid.square(32)
    x = disk(200, (0.5, 0.5), 0.12)
    p = Particles.uniform(x, 1.0, grid.dx ** 2 / 4, 1e3, 0.3)
    d = x - 0.5
    p.v = torch.stack([-2 * d[:, 1] + d[:, 0], 2 * d[:, 0]], 1)
    p.F = torch.diag(torch.tensor([1.1, 0.92], dtype=torch.float64)).expand(p.n, 2, 2).clone()
    e0 = total_energy(p, p.initial_state())
    curves = {}
    for drag in (0.0, 20.0):
        sim = Simulator(grid, dt=2e-4, drag=drag, walls=Walls.none())
        es = [e0]
        sim.rollout(p, 300, on_step=lambda t, s: es.append(total_energy(p, s)) if t % 20 == 0 else None)
        curves[drag] = es
    damped, free = curves[20.0], curves[0.0]
    assert all(b <= a for a, b in zip(damped, damped[1:])), damped
    assert all(d < f for d, f in zip(damped[1:], free[1:]))
    assert damped[-1] < 0.25 * e0


@pytest.mark.parametrize("backend", BACKENDS)
def test_slip_floor_is_not_penetrated(backend):
    """A disk thrown down onto a slip floor (band 3 nodes): no particle passes the last band node (y = 2 dx), and the
    body does reach the floor. Without walls the same body falls through to the clamp."""
    grid = Grid.square(32)
    band = 3
    p = Particles.uniform(disk(200, (0.5, 0.25), 0.1), 1.0, grid.dx ** 2 / 4, 1e3, 0.3)
    p.v = torch.tensor([0.5, -2.0], dtype=torch.float64).expand(p.n, 2).clone()
    steps = 1500 if backend == "compiled" else 400
    lows = []
    sim = Simulator(grid, dt=1e-4, gravity=(0, -9.8), walls=Walls.all("slip", band), backend=backend)
    s = sim.rollout(p, steps, on_step=lambda t, s: lows.append(float(s.x[:, 1].min()) / grid.dx)).final
    assert min(lows) > band - 1, min(lows)
    assert min(lows) < band + 0.5  # it did reach the floor
    assert float(s.x[:, 1].min()) / grid.dx > band - 1
    with torch.no_grad():
        s_free = Simulator(grid, dt=1e-4, gravity=(0, -9.8), walls=Walls.none()).rollout(p, 1500).final
    assert float(s_free.x[:, 1].min()) / grid.dx < band - 1
