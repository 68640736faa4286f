"""Rollout gradients through walls and the out-of-domain clamp, for quadratic and cubic splines, both backends.

float64 backward against central finite differences of directional derivatives (as test_sim_gradients.py), in
scenes where the walls or the clamp really act:

* ``slip_floor``: a disk thrown at the floor with slip walls (3-node band) on every side; it lands and slides.
* ``sticky_wall``: a disk thrown at the left wall, every wall sticky (2-node band); it sticks.
* ``clamp``: no walls, ``out_of_domain="clamp"``; a disk thrown right leaves the domain and its front particles are
  clamped to the last position where their stencil fits.

Walls and the clamp are piecewise smooth: a slip wall switches where a node's velocity into it changes sign, the clamp
where a particle reaches the bound. The scenes keep those switches away from the finite-difference perturbations
(velocities into walls are large; h is 1e-6), so the rollout is smooth at the checked point and the derivatives must
agree to 1e-6. Each scene also checks that its wall or clamp changed the result (the check is not vacuous) and the
compiled backward against the reference (pure-torch autograd) backward.
"""

from __future__ import annotations

import math

import pytest
import torch

from mpmtorch import FixedCorotated, Grid, Particles, Simulator, Walls
from mpmtorch.ops.stencil import margins

f64 = torch.float64
GRID = Grid.square(16)
N, T, DT = 64, 50, 5e-4
FD_TOL = 1e-6
MATCH_TOL = 1e-9

pytestmark = pytest.mark.usefixtures("one_thread")

SCENES = {
    # center, radius, initial velocity, walls, out_of_domain
    "slip_floor": ((0.45, 0.3), 0.12, (0.8, -3.0), Walls.all("slip", 3), "clamp"),
    "sticky_wall": ((0.26, 0.5), 0.12, (-3.0, 0.4), Walls.all("sticky", 2), "clamp"),
    "clamp": ((0.8, 0.5), 0.1, (6.0, 0.5), Walls.none(), "clamp"),
}


def disk(n: int, center, radius: float, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    th = 2 * math.pi * torch.rand(n, dtype=f64, generator=gen)
    r = radius * torch.rand(n, dtype=f64, generator=gen).sqrt()
    return torch.stack([center[0] + r * th.cos(), center[1] + r * th.sin()], 1)


class Scene:
    def __init__(self, name: str, order: int, seed: int = 0):
        center, radius, vel, self.walls, self.out_of_domain = SCENES[name]
        gen = torch.Generator().manual_seed(seed + 7)
        self.name, self.order = name, order
        self.x0 = disk(N, center, radius, seed)
        self.v0 = torch.tensor(vel, dtype=f64) + 0.2 * torch.randn(N, 2, dtype=f64, generator=gen)
        self.wx = torch.randn(N, 2, dtype=f64, generator=gen)
        self.wv = torch.randn(N, 2, dtype=f64, generator=gen)
        self.wF = torch.randn(N, 2, 2, dtype=f64, generator=gen)
        self.dx_dir = torch.randn(N, 2, dtype=f64, generator=gen)
        self.dv_dir = torch.randn(N, 2, dtype=f64, generator=gen)

    def simulator(self, backend: str, walls=None) -> Simulator:
        return Simulator(GRID, [FixedCorotated()], dt=DT, gravity=(0.0, -9.8), order=self.order, backend=backend,
                         walls=self.walls if walls is None else walls, out_of_domain=self.out_of_domain)

    def final(self, sim: Simulator, x, v):
        p = Particles.uniform(x, 1.0, GRID.dx ** 2 / 4, 400.0, 0.3)
        p.v = v
        return sim.rollout(p, T).final

    def loss(self, s) -> torch.Tensor:
        return (self.wx * s.x).sum() + 0.1 * (self.wF * s.F).sum() + 0.01 * (self.wv * s.v).sum()


def directional_error(f, base, grad, direction, h) -> tuple[float, float, float]:
    analytic = float((grad * direction).sum())
    with torch.no_grad():
        fd = (float(f(base + h * direction)) - float(f(base - h * direction))) / (2 * h)
    return analytic, fd, abs(analytic - fd) / max(abs(analytic), abs(fd), 1e-300)


def gradients(sc: Scene, backend: str):
    sim = sc.simulator(backend)
    x = sc.x0.clone().requires_grad_()
    v = sc.v0.clone().requires_grad_()
    final = sc.final(sim, x, v)
    sc.loss(final).backward()
    return sim, final, x.grad, v.grad


def assert_active(sc: Scene, final) -> None:
    """The wall or the clamp changed this rollout."""
    if sc.name == "clamp":
        lo_m, hi_m = margins(sc.order)
        bound = GRID.origin[0] + (GRID.res[0] - hi_m - 1e-3) * GRID.dx
        clamped = int((final.x[:, 0].detach() >= bound - 1e-12).sum())
        assert clamped >= 5, f"only {clamped} particles reached the clamp"
        return
    free = sc.final(sc.simulator("compiled", walls=Walls.none()), sc.x0, sc.v0)
    moved = float((free.x - final.x.detach()).abs().max())
    assert moved > 0.25 * GRID.dx, f"the walls moved particles by only {moved:.3g}"


@pytest.mark.parametrize("backend", ["compiled", "reference"])
@pytest.mark.parametrize("order", [2, 3], ids=["quadratic", "cubic"])
@pytest.mark.parametrize("scene", sorted(SCENES))
def test_rollout_gradient_through_walls_and_clamp(scene, order, backend):
    sc = Scene(scene, order)
    sim, final, gx, gv = gradients(sc, backend)
    assert_active(sc, final)
    assert torch.isfinite(gx).all() and torch.isfinite(gv).all()
    for what, base, grad, d, f in (
            ("x0", sc.x0, gx, sc.dx_dir, lambda xx: sc.loss(sc.final(sim, xx, sc.v0))),
            ("v0", sc.v0, gv, sc.dv_dir, lambda vv: sc.loss(sc.final(sim, sc.x0, vv)))):
        analytic, fd, err = directional_error(f, base, grad, d, 1e-6)
        print(f"{scene} order {order} {backend} d/d{what}: backward {analytic:.12e} fd {fd:.12e} rel err {err:.2e}")
        assert abs(analytic) > 1e-6, f"d/d{what}: vanishing derivative, the check would be vacuous"
        assert err <= FD_TOL, f"{scene} order {order} {backend} d/d{what}: {analytic} vs {fd} (rel err {err:.2e})"


@pytest.mark.parametrize("order", [2, 3], ids=["quadratic", "cubic"])
@pytest.mark.parametrize("scene", sorted(SCENES))
def test_compiled_and_reference_backward_agree(scene, order):
    sc = Scene(scene, order)
    _, _, gx_c, gv_c = gradients(sc, "compiled")
    _, _, gx_r, gv_r = gradients(sc, "reference")
    for a, b, what in ((gx_c, gx_r, "x0"), (gv_c, gv_r, "v0")):
        err = float((a - b).abs().max()) / float(b.abs().max())
        assert err < MATCH_TOL, f"{scene} order {order} d/d{what}: compiled vs reference rel err {err:.2e}"


def test_clamped_particles_have_zero_gradient_across_the_bound():
    """A particle held at the clamp bound in the last step does not move with its own x0 along x."""
    sc = Scene("clamp", 2)
    sim, final, gx, _ = gradients(sc, "compiled")
    lo_m, hi_m = margins(2)
    bound = GRID.origin[0] + (GRID.res[0] - hi_m - 1e-3) * GRID.dx
    at_bound = final.x[:, 0].detach() >= bound - 1e-12
    x = sc.x0.clone().requires_grad_()
    fx = sc.final(sim, x, sc.v0).x
    (g,) = torch.autograd.grad(fx[at_bound, 0].sum(), x)
    assert int(at_bound.sum()) > 0 and float(g[at_bound, 0].abs().max()) == 0.0
