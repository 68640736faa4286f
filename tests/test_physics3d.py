"""Physics of the simulator in 3D (issue #11): rest, exact free fall, conservation of mass, linear and APIC angular
momentum, stress-free rigid rotations, gradients of multi-step rollouts (through walls too), compiled vs reference
agreement, F controls [N, 3, 3] and bad input.

Angular momentum in 3D (MLS-MPM, quadratic B-spline, D_p = sum_i w_ip (x_i - x_p)(x_i - x_p)^T = dx^2/4 I): P2G
scatters w_ip (m_p v_p + A_p (x_i - x_p)), and sum_i w_ip x_i x (A_p (x_i - x_p)) = eps : (A_p D_p), i.e. component
a is (dx^2/4) eps_abc A_cb. The stress part of A_p is symmetric and drops out, so
    L = sum_p m_p x_p x v_p + sum_p m_p (dx^2/4) (C_21 - C_12, C_02 - C_20, C_10 - C_01)
is what the grid carries and G2P returns (cubic: dx^2/3). It is conserved to round-off with walls and gravity off;
the first sum alone is not (checked with a spinning body).
"""

from __future__ import annotations

import math

import pytest
import torch

from mpmtorch import (FControl, FixedCorotated, Grid, NeoHookean, Particles, Simulator, Snow, Wall, Walls,
                      kirchhoff_stress, p2g_mass)
from mpmtorch.control.losses import GridMassLoss, PositionLoss

pytestmark = pytest.mark.usefixtures("one_thread")

F64 = torch.float64
BACKENDS = ["compiled", "reference"]


def ball(n: int, center, radius: float, seed: int = 0, dtype=F64) -> torch.Tensor:
    """[n, 3] positions uniform in a ball."""
    gen = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, dtype=F64, generator=gen)
    d = d / d.norm(dim=1, keepdim=True)
    r = radius * torch.rand(n, 1, dtype=F64, generator=gen) ** (1.0 / 3.0)
    return (torch.tensor(center, dtype=F64) + r * d).to(dtype)


def random_rotations(n: int, seed: int) -> torch.Tensor:
    Q, Rr = torch.linalg.qr(torch.randn(n, 3, 3, generator=torch.Generator().manual_seed(seed), dtype=F64))
    Q = Q * torch.sign(torch.diagonal(Rr, dim1=1, dim2=2))[:, None, :]
    Q[:, :, 0] = torch.where((torch.linalg.det(Q) < 0)[:, None], -Q[:, :, 0], Q[:, :, 0])
    return Q.contiguous()


def randomized_body(grid: Grid, n: int = 120, seed: int = 1, E: float = 1e3) -> Particles:
    """An elastic ball with random velocities, F near I and random C (APIC), unequal masses."""
    gen = torch.Generator().manual_seed(seed)
    p = Particles.uniform(ball(n, (0.5, 0.5, 0.5), 0.15, seed), 1.0, grid.dx ** 3 / 8, E, 0.3)
    p.mass = p.mass * (0.5 + torch.rand(n, dtype=F64, generator=gen))
    p.v = 0.3 * torch.randn(n, 3, dtype=F64, generator=gen)
    p.F = torch.eye(3, dtype=F64) + 0.05 * torch.randn(n, 3, 3, dtype=F64, generator=gen)
    p.C = 0.5 * torch.randn(n, 3, 3, dtype=F64, generator=gen)
    return p


def angular_momentum(p: Particles, s, dx: float, apic: bool = True) -> torch.Tensor:
    m = p.mass
    L = (m[:, None] * torch.linalg.cross(s.x, s.v)).sum(0)
    if apic:
        C = s.C
        axial = torch.stack([C[:, 2, 1] - C[:, 1, 2], C[:, 0, 2] - C[:, 2, 0], C[:, 1, 0] - C[:, 0, 1]], 1)
        L = L + (m[:, None] * (dx * dx / 4.0) * axial).sum(0)
    return L


def test_grid_cube_and_six_walls():
    g = Grid.cube(16)
    assert g.dim == 3 and g.res == (17, 17, 17) and g.origin == (0.0, 0.0, 0.0)
    assert Grid(res=(5, 6, 7), dx=0.1).origin == (0.0, 0.0, 0.0)
    w = Walls(bottom=Wall("sticky", 2))
    kinds, bands = w.kernel_args(3)
    assert kinds == [1, 1, 2, 1, 1, 1] and bands == [3, 3, 2, 3, 3, 3]
    assert w.kernel_args(2) == (kinds[:4], bands[:4])
    with pytest.raises(ValueError, match="2 entries .2D. or 3 entries .3D."):
        Grid(res=(5, 5, 5), dx=0.1, origin=(0.0, 0.0))


@pytest.mark.parametrize("backend", BACKENDS)
def test_body_at_rest_stays_at_rest(backend):
    grid = Grid.cube(10)
    a = Particles.uniform(ball(60, (0.35, 0.5, 0.5), 0.12, 0), 1.0, grid.dx ** 3 / 8, 1e3, 0.3, material=0)
    b = Particles.uniform(ball(60, (0.65, 0.5, 0.5), 0.12, 1), 1.0, grid.dx ** 3 / 8, 1e3, 0.3, material=1)
    p = a.cat(b)
    sim = Simulator(grid, [FixedCorotated(), NeoHookean()], dt=5e-4, gravity=(0, 0, 0), backend=backend)
    s = sim.rollout(p, 10).final
    assert torch.equal(s.x, p.x)
    assert float(s.v.abs().max()) == 0.0 and float(s.C.abs().max()) == 0.0
    assert torch.equal(s.F, torch.eye(3, dtype=F64).expand_as(s.F))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float32, F64], ids=["float32", "float64"])
def test_stress_free_free_fall_is_exact(backend, dtype):
    grid = Grid.cube(16)
    n_steps, dt = 30, 1e-3
    gravity = (0.5, -9.8, 1.5)
    x0 = ball(100, (0.5, 0.6, 0.5), 0.12, dtype=dtype)
    p = Particles.uniform(x0, 1.0, grid.dx ** 3 / 8, 0.0, 0.3)
    v0 = torch.tensor([0.3, -0.2, 0.1], dtype=dtype)
    p.v = v0.expand(p.n, 3).clone()
    # With the default grid-mass threshold (test_default_mass_threshold_keeps_nearly_empty_nodes).
    sim = Simulator(grid, dt=dt, gravity=gravity, walls=Walls.none(), backend=backend)
    s = sim.rollout(p, n_steps).final
    g = torch.tensor(gravity, dtype=F64)
    n = n_steps
    x_exact = x0.double() + n * dt * v0.double() + dt * dt * g * n * (n + 1) / 2
    tol = {F64: 1e-13, torch.float32: 2e-6}[dtype]
    assert float((s.x.double() - x_exact).abs().max()) <= tol
    assert float((s.v.double() - (v0.double() + n * dt * g)).abs().max()) <= tol * 100


@pytest.mark.parametrize("backend", BACKENDS)
def test_mass_and_linear_momentum_are_conserved(backend):
    grid = Grid.cube(12)
    p = randomized_body(grid)
    sim = Simulator(grid, dt=2e-4, gravity=(0, 0, 0), walls=Walls.none(), backend=backend)
    s0 = sim.initial_state(p)
    s = sim.rollout(p, 15).final
    total = float(p.mass.sum())
    gm = p2g_mass(s.x, p.mass, grid.origin, grid.dx, grid.res, 2, backend=backend)
    assert gm.shape == grid.res
    assert abs(float(gm.sum()) - total) <= 1e-14 * total
    P0, P1 = (p.mass[:, None] * s0.v).sum(0), (p.mass[:, None] * s.v).sum(0)
    assert float((P1 - P0).abs().max()) <= 1e-13 * float(p.mass.sum())


@pytest.mark.parametrize("backend", BACKENDS)
def test_apic_angular_momentum_is_conserved(backend):
    grid = Grid.cube(12)
    p = randomized_body(grid)
    # Spin it about a tilted axis through the centre: omega x (x - c) on top of the random velocities.
    omega = torch.tensor([1.0, -2.0, 3.0], dtype=F64)
    p.v = p.v + torch.linalg.cross(omega.expand(p.n, 3), p.x - 0.5)
    sim = Simulator(grid, dt=2e-4, gravity=(0, 0, 0), walls=Walls.none(), backend=backend)
    s0 = sim.initial_state(p)
    s = sim.rollout(p, 15).final
    L0, L1 = angular_momentum(p, s0, grid.dx), angular_momentum(p, s, grid.dx)
    scale = float(L0.abs().max())
    assert float((L1 - L0).abs().max()) <= 1e-12 * scale
    # Without the C term the first sum drifts by far more than round-off.
    l0, l1 = angular_momentum(p, s0, grid.dx, apic=False), angular_momentum(p, s, grid.dx, apic=False)
    assert float((l1 - l0).abs().max()) > 1e-6 * scale


def test_rigid_rotation_is_stress_free():
    R = random_rotations(16, 3)
    mu, lam = torch.full((16,), 3.0, dtype=F64), torch.full((16,), 5.0, dtype=F64)
    for material in (0, 1):
        tau = kirchhoff_stress(R, mu, lam, torch.full((16,), material, dtype=torch.int32))
        assert float(tau.abs().max()) <= 1e-12
    # And in the simulator: a rotated rest body with zero velocity stays put.
    grid = Grid.cube(10)
    p = Particles.uniform(ball(50, (0.5, 0.5, 0.5), 0.15, 2), 1.0, grid.dx ** 3 / 8, 1e4, 0.3)
    p.F = random_rotations(50, 4)
    sim = Simulator(grid, dt=2e-4, gravity=(0, 0, 0))
    s = sim.rollout(p, 5).final
    assert float(s.v.abs().max()) <= 1e-10 and float((s.x - p.x).abs().max()) <= 1e-14


def _small_scene(walls, backend="compiled", n=12, gravity=(0.0, -9.8, 0.0)):
    grid = Grid.cube(8)
    p = Particles.uniform(ball(n, (0.5, 0.22, 0.5), 0.1, 5), 1.0, grid.dx ** 3 / 8, 2e2, 0.3)
    gen = torch.Generator().manual_seed(9)
    p.v = torch.tensor([0.0, -1.5, 0.0], dtype=F64) + 0.2 * torch.randn(n, 3, dtype=F64, generator=gen)
    sim = Simulator(grid, dt=1e-3, gravity=gravity, walls=walls, backend=backend, dt_policy="ignore")
    return grid, p, sim


@pytest.mark.parametrize("walls", ["none", "slip", "sticky"])
def test_rollout_gradcheck(walls):
    w = Walls.none() if walls == "none" else Walls.all(walls, 2)
    grid, p, sim = _small_scene(w)

    def run(x0, v0, F0):
        q = Particles(x=x0, mass=p.mass, vol=p.vol, E=p.E, nu=p.nu, material=p.material, v=v0, F=F0)
        s = sim.rollout(q, 4).final
        return s.x, s.v, s.F

    F0 = torch.eye(3, dtype=F64).repeat(p.n, 1, 1) + 0.02 * torch.randn(p.n, 3, 3, dtype=F64,
                                                                       generator=torch.Generator().manual_seed(2))
    args = (p.x.clone().requires_grad_(), p.v.clone().requires_grad_(), F0.requires_grad_())
    assert torch.autograd.gradcheck(run, args, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_compiled_matches_reference_rollout():
    w = Walls(bottom=Wall("sticky", 2), top=Wall("none", 0))
    _, p, sim_c = _small_scene(w, "compiled", n=40)
    _, _, sim_r = _small_scene(w, "reference", n=40)
    p.C = 0.3 * torch.randn(p.n, 3, 3, dtype=F64, generator=torch.Generator().manual_seed(1))
    x0 = p.x.clone().requires_grad_()
    p.x = x0
    sc = sim_c.rollout(p, 12).final
    sr = sim_r.rollout(p, 12).final
    for a, b in zip((sc.x, sc.v, sc.C, sc.F), (sr.x, sr.v, sr.C, sr.F)):
        assert float((a - b).detach().abs().max()) <= 1e-10 * max(1.0, float(b.detach().abs().max()))
    gc = torch.autograd.grad((sc.x.square().sum() + sc.v.sum()), x0)[0]
    gr = torch.autograd.grad((sr.x.square().sum() + sr.v.sum()), x0)[0]
    assert float((gc - gr).abs().max()) <= 1e-9 * max(1.0, float(gr.abs().max()))


@pytest.mark.parametrize("mode", ["add", "multiply", "set"])
def test_f_controls_in_3d(mode):
    grid, p, sim = _small_scene(Walls.all("slip", 2), gravity=(0.0, 0.0, 0.0))
    ctrl = FControl.every(2, 4, p.n, mode, dim=3)
    assert all(U.shape == (p.n, 3, 3) for U in ctrl.controls.values())
    s_free = sim.rollout(p, 4).final
    s_ctrl = sim.rollout(p, 4, controls=ctrl).final
    if mode != "set":
        assert torch.allclose(s_ctrl.x, s_free.x, atol=1e-14, rtol=0)  # neutral controls are no-ops
    target = p.x.detach() + 0.01
    loss = PositionLoss(target)(s_ctrl)
    grads = torch.autograd.grad(loss, [ctrl.controls[t] for t in ctrl.steps])
    assert all(g.shape == (p.n, 3, 3) and bool(torch.isfinite(g).all()) for g in grads)
    assert float(sum(g.abs().sum() for g in grads)) > 0
    with pytest.raises(ValueError, match=r"\[N, 3, 3\]"):
        FControl({0: torch.zeros(p.n, 4, 4, dtype=F64)})


def test_grid_mass_loss_3d():
    grid, p, sim = _small_scene(Walls.all("slip", 2), gravity=(0.0, 0.0, 0.0))
    target = ball(30, (0.5, 0.3, 0.5), 0.1, 8)
    loss = GridMassLoss(target, torch.full((30,), float(p.mass.sum()) / 30, dtype=F64), grid, p.mass)
    x0 = p.x.clone().requires_grad_()
    p.x = x0
    value = loss(sim.rollout(p, 3).final)
    (g,) = torch.autograd.grad(value, x0)
    assert value.shape == () and g.shape == (p.n, 3) and float(g.abs().sum()) > 0


def test_bad_input_in_3d_is_named():
    grid = Grid.cube(8)
    p2 = Particles.uniform(torch.full((5, 2), 0.5, dtype=F64), 1.0, 1e-3, 1e3, 0.3)
    with pytest.raises(ValueError, match=r"particles\.x must be \[N, 3\] on this 3D grid"):
        Simulator(grid, gravity=(0, 0, 0)).rollout(p2, 1)
    with pytest.raises(ValueError, match="gravity must have 3 entries"):
        Simulator(grid, gravity=(0, -9.8))
    with pytest.raises(ValueError, match="F must be \\[n, 3, 3\\]"):
        from mpmtorch.physics.plasticity3d import clamp_singular_values_3d

        clamp_singular_values_3d(torch.eye(2, dtype=F64).expand(4, 2, 2), 0.9, 1.1)


def test_sphere_to_torus_morph_tiny():
    """Issue #11 item 4 at library level (the Hydra app is still 2D): F controls pull a sphere toward a torus on an
    10^3-cell grid; a few Adam steps on the grid-mass loss lower it."""
    from mpmtorch.shapes.solids import sample_particles_3d, sphere, torus

    grid = Grid.cube(10)
    body = sample_particles_3d(sphere((0.5, 0.5, 0.5), 0.2), grid.dx, ppc=1, E=2e2, nu=0.3)
    target = sample_particles_3d(torus((0.5, 0.5, 0.5), 0.2, 0.08), grid.dx, ppc=1)
    sim = Simulator(grid, dt=2e-3, gravity=(0.0, 0.0, 0.0), walls=Walls.all("slip", 2), dt_policy="ignore")
    loss_fn = GridMassLoss(target.x, target.mass, grid, body.mass)
    ctrl = FControl.every(4, 8, body.n, "add", dim=3)
    params = [ctrl.controls[t] for t in ctrl.steps]
    opt = torch.optim.Adam(params, lr=0.05)
    losses = []
    for _ in range(4):
        opt.zero_grad()
        loss = loss_fn(sim.rollout(body, 8, controls=ctrl).final)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert all(math.isfinite(v) for v in losses)
    assert losses[-1] < losses[0], losses


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float32, F64], ids=["float32", "float64"])
def test_default_mass_threshold_keeps_nearly_empty_nodes(backend, dtype):
    """A particle 0.01 cells short of its stencil's edge on every axis gives its corner node a weight of
    (0.01^2 / 2)^3 = 1.25e-13. The old default threshold (1e-9 x the mean particle mass) treated that node as empty:
    its velocity was zeroed and the particle lost 1.25e-13 of its velocity (and the body that momentum) every step.
    The default threshold (eps^2 of the dtype x the mean particle mass) keeps it: free fall stays exact, and the
    gradients stay finite in float32 too."""
    from mpmtorch.physics.simulator import default_mass_threshold

    grid = Grid.cube(8)
    # Quadratic stencil: base = floor(xi - 0.5), f = xi - base in [0.5, 1.5); f = 1.49 on every axis.
    xi = 4.49
    x0 = torch.full((1, 3), xi * grid.dx, dtype=dtype)
    mass = 1e-3
    p = Particles.uniform(x0, mass / (grid.dx ** 3 / 8), grid.dx ** 3 / 8, 0.0, 0.3)
    v0 = torch.tensor([[1.0, 0.0, 0.5]], dtype=dtype)  # 0.004 cells in 5 steps: f stays below 1.5
    p.v = v0.clone()
    gravity, dt, n = (0.0, -1.0, 0.0), 1e-4, 5
    corner = (0.5 * (1.5 - 1.49) ** 2) ** 3 * mass
    assert corner < 1e-9 * mass and corner > default_mass_threshold(mass, dtype)
    exact_v = v0.double() + n * dt * torch.tensor(gravity, dtype=F64)
    tol = {F64: 2e-15, torch.float32: 5e-7}[dtype]  # a few ulps of |v| = 1
    s = Simulator(grid, dt=dt, gravity=gravity, walls=Walls.none(), backend=backend).rollout(p, n).final
    assert float((s.v.double() - exact_v).abs().max()) <= tol
    if dtype == F64:  # the old threshold's loss is far above float64 round-off
        old = Simulator(grid, dt=dt, gravity=gravity, walls=Walls.none(), backend=backend,
                        mass_threshold=1e-9 * mass).rollout(p, n).final
        assert float((old.v - exact_v).abs().max()) > 100 * tol
    x = x0.clone().requires_grad_()
    q = Particles(x=x, mass=p.mass, vol=p.vol, E=p.E, nu=p.nu, material=p.material, v=p.v)
    s = Simulator(grid, dt=dt, gravity=gravity, walls=Walls.none(), backend=backend).rollout(q, n).final
    (g,) = torch.autograd.grad((s.x ** 2).sum() + (s.C ** 2).sum(), x)
    assert bool(torch.isfinite(g).all())


# ------------------------------------------------------------------------------------------------ threads


@pytest.mark.parametrize("dtype", [torch.float32, F64], ids=["float32", "float64"])
def test_a_3d_rollout_is_bit_identical_on_one_and_two_threads(dtype, restore_threads):
    """The 3D scatter passes run bins cut along all three axes in eight phases, each phase's bins split between the
    threads by particle count (csrc/cpu/strip_schedule.h). Two balls (one fixed-corotated, one neo-Hookean, their
    particles interleaved so that lane blocks mix materials) of 12,000 particles, enough that the phases run on both
    threads and the binning in parallel chunks: the forward alone (the fused stress) and forward + backward (the
    stress op, then the substep) give the same bits on 1 and 2 threads."""
    grid = Grid.cube(24)
    x = torch.cat([ball(6000, (0.38, 0.5, 0.5), 0.16, 3, dtype), ball(6000, (0.62, 0.52, 0.48), 0.16, 4, dtype)])
    mixed = torch.randperm(12000, generator=torch.Generator().manual_seed(5))
    material = (torch.arange(12000) >= 6000).long()[mixed]
    p = Particles.uniform(x[mixed].contiguous(), 1.0, grid.dx ** 3 / 8, 1e3, 0.3)
    p = Particles(x=p.x, mass=p.mass, vol=p.vol, E=p.E, nu=p.nu, material=material)
    sim = Simulator(grid, [FixedCorotated(), NeoHookean()], dt=2e-4, gravity=(0.0, -9.8, 0.0))
    results = {}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        with torch.no_grad():
            forward = sim.rollout(p, 8).final
        F0 = torch.eye(3, dtype=dtype).repeat(12000, 1, 1).mul(1.01).requires_grad_()
        q = Particles(x=p.x, mass=p.mass, vol=p.vol, E=p.E, nu=p.nu, material=p.material, F=F0)
        final = sim.rollout(q, 8).final
        (final.x.sin().sum() + (final.F ** 2).sum()).backward()
        results[threads] = (forward.x, forward.F, final.x.detach(), F0.grad)
    for name, a, b in zip(("forward x", "forward F", "x", "dL/dF0"), results[1], results[2]):
        assert torch.equal(a, b), f"{name} differs between 1 and 2 threads ({dtype})"
    assert bool((results[1][0] != x[mixed]).any())  # the bodies moved


def test_binning_many_particles_on_a_fine_3d_grid(restore_threads):
    """200,000 particles on a 96³ grid (35,937 bins): the schedule bins them in parallel chunks, fewer chunks than
    their count alone asks for (the count table is capped, csrc/cpu/strip_schedule.h). Every particle lands once: the
    grid mass matches the reference twin and is bit-identical on 1 and 2 threads."""
    grid = Grid.cube(96)
    x = ball(200_000, (0.5, 0.5, 0.5), 0.4, 7)
    mass = torch.rand(200_000, generator=torch.Generator().manual_seed(8), dtype=F64)
    masses = {}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        masses[threads] = p2g_mass(x, mass, grid.origin, grid.dx, grid.res, 2)
    assert torch.equal(masses[1], masses[2])
    expected = p2g_mass(x, mass, grid.origin, grid.dx, grid.res, 2, backend="reference")
    torch.testing.assert_close(masses[1], expected, rtol=1e-12, atol=1e-12)
    assert float(masses[1].sum()) == pytest.approx(float(mass.sum()), rel=1e-12)
