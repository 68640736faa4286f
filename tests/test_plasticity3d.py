"""Snow's plastic projection and the fluid's F reset in 3D (issue #11): the 2D rules applied per singular value,
with finite, exact gradients (float64 gradcheck) including at repeated singular values."""

from __future__ import annotations

import pytest
import torch

from mpmtorch import FixedCorotated, Fluid, Grid, Particles, Simulator, Snow, Walls
from mpmtorch.physics.materials import Material, clamp_singular_values_2d
from mpmtorch.physics.plasticity3d import clamp_singular_values_3d, clamp_symmetric, det3
from mpmtorch.ops.rotation import signed_svd_3d

pytestmark = pytest.mark.usefixtures("one_thread")

F64 = torch.float64
LO, HI = 0.975, 1.0075  # Snow's default 1 - theta_c, 1 + theta_s


def rotations(n: int, seed: int) -> torch.Tensor:
    Q, Rr = torch.linalg.qr(torch.randn(n, 3, 3, generator=torch.Generator().manual_seed(seed), dtype=F64))
    Q = Q * torch.sign(torch.diagonal(Rr, dim1=1, dim2=2))[:, None, :]
    Q[:, :, 0] = torch.where((torch.linalg.det(Q) < 0)[:, None], -Q[:, :, 0], Q[:, :, 0])
    return Q


def with_singular_values(sigma) -> torch.Tensor:
    """F = U diag(sigma) V^T [n, 3, 3] with random rotations U, V (sigma [n, 3], signs kept)."""
    sigma = torch.as_tensor(sigma, dtype=F64)
    n = sigma.shape[0]
    return (rotations(n, 1) @ torch.diag_embed(sigma) @ rotations(n, 2).transpose(1, 2)).contiguous()


def test_clamp_is_the_rule_per_singular_value():
    sigma = torch.tensor([[1.05, 1.0, 0.9], [1.2, 1.2, 0.95], [1.0, 0.99, -0.98], [1.001, 1.0, 0.98],
                          [0.5, 0.4, 0.3], [1.1, 1.1, 1.1]], dtype=F64)
    F = with_singular_values(sigma)
    Fc, ratio = clamp_singular_values_3d(F, LO, HI)
    U, s, V = signed_svd_3d(F)
    expected = U @ torch.diag_embed(s.clamp(LO, HI)) @ V.transpose(1, 2)
    assert float((Fc - expected).abs().max()) <= 1e-13
    assert torch.allclose(ratio, (s / s.clamp(LO, HI)).prod(1), rtol=1e-12, atol=0)
    assert torch.allclose(ratio, det3(F) / det3(Fc), rtol=1e-12, atol=0)
    # An inverted F (det < 0) comes out with positive singular values in [lo, hi], as in 2D.
    _, s_c, _ = signed_svd_3d(Fc)
    assert bool((s_c >= LO - 1e-12).all() and (s_c <= HI + 1e-12).all())
    # Particle 3 needs no clamp: it keeps F exactly.
    assert torch.equal(Fc[3], F[3]) and float(ratio[3]) == 1.0


def test_clamp_matches_the_2d_rule_on_a_plane():
    """F = blockdiag(F2, 1): the 3D clamp is the 2D clamp of F2 with the third singular value (1) untouched."""
    gen = torch.Generator().manual_seed(3)
    F2 = torch.eye(2, dtype=F64) + 0.08 * torch.randn(16, 2, 2, dtype=F64, generator=gen)
    F3 = torch.zeros(16, 3, 3, dtype=F64)
    F3[:, :2, :2], F3[:, 2, 2] = F2, 1.0
    c2, r2 = clamp_singular_values_2d(F2, LO, HI)
    c3, r3 = clamp_singular_values_3d(F3, LO, HI)
    assert float((c3[:, :2, :2] - c2).abs().max()) <= 1e-12
    assert float((c3[:, 2, 2] - 1.0).abs().max()) <= 1e-12 and float(c3[:, :2, 2].abs().max()) <= 1e-12
    assert torch.allclose(r3, r2, rtol=1e-12, atol=0)


@pytest.mark.parametrize("sigma", [
    [1.05, 1.0, 0.9],     # distinct, two clamped
    [1.2, 1.2, 0.95],     # a repeated pair, both clamped (above hi)
    [1.2, 0.99, 0.99],    # a repeated pair inside [lo, hi], another clamped
    [1.1, 1.1, 1.1],      # all equal (S = 1.1 I), all clamped
    [1.0, 0.99, -0.98],   # inverted
], ids=["distinct", "repeated-clamped", "repeated-inside", "isotropic", "inverted"])
def test_clamp_gradcheck(sigma):
    F = with_singular_values([sigma, [1.03, 0.96, 0.92]]).requires_grad_()
    assert torch.autograd.gradcheck(lambda F: clamp_singular_values_3d(F, LO, HI), (F,), eps=1e-7, atol=1e-7)


def test_symmetric_clamp_gradcheck_at_exactly_repeated_eigenvalues():
    """S with eigenvalues exactly (1.2, 1.2, 0.99) and exactly 1.1 I: the divided differences stay finite."""
    V = rotations(2, 5)
    S = V @ torch.diag_embed(torch.tensor([[1.2, 1.2, 0.99], [1.1, 1.1, 1.1]], dtype=F64)) @ V.transpose(1, 2)
    S = (0.5 * (S + S.transpose(1, 2))).requires_grad_()
    out = clamp_symmetric(S, LO, HI)
    g = torch.autograd.grad(out.sum(), S)[0]
    assert bool(torch.isfinite(g).all())
    assert torch.autograd.gradcheck(lambda S: clamp_symmetric(S, LO, HI), (S,), eps=1e-7, atol=1e-7)


def ball(n, center, radius, seed=0):
    gen = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, dtype=F64, generator=gen)
    d = d / d.norm(dim=1, keepdim=True)
    r = radius * torch.rand(n, 1, dtype=F64, generator=gen) ** (1.0 / 3.0)
    return torch.tensor(center, dtype=F64) + r * d


def squeezed_body(grid, n=60, E=2e3):
    p = Particles.uniform(ball(n, (0.5, 0.5, 0.5), 0.15), 1.0, grid.dx ** 3 / 8, E, 0.3)
    gen = torch.Generator().manual_seed(7)
    p.F = torch.diag(torch.tensor([0.96, 1.0, 1.02], dtype=F64)).expand(n, 3, 3) + \
        0.01 * torch.randn(n, 3, 3, dtype=F64, generator=gen)
    p.v = 0.2 * torch.randn(n, 3, dtype=F64, generator=gen)
    return p


@pytest.mark.parametrize("backend", ["compiled", "reference"])
def test_snow_step_in_3d_is_the_elastic_step_then_the_clamp(backend):
    """Step 1 of 3D snow (Jp = 1: no hardening yet) is the fixed-corotated step followed by the clamp, with the
    volume change in Jp; step 2 feels the hardened Lame parameters mu, lam e^{xi (1 - Jp)}."""
    grid = Grid.cube(10)
    p = squeezed_body(grid)
    kw = dict(dt=2e-4, gravity=(0.0, 0.0, 0.0), walls=Walls.none(), backend=backend)
    snow = Snow()
    elastic = Simulator(grid, [FixedCorotated()], **kw).rollout(p, 1).final
    sim = Simulator(grid, [snow], **kw)
    s1 = sim.rollout(p, 1).final
    Fc, ratio = clamp_singular_values_3d(elastic.F, 1 - snow.theta_c, 1 + snow.theta_s)
    assert float((s1.F - Fc).abs().max()) <= 1e-13 and float((s1.x - elastic.x).abs().max()) == 0.0
    assert torch.allclose(s1.plastic["Jp"], ratio.clamp(snow.jp_min, snow.jp_max), rtol=1e-13, atol=0)
    assert float((s1.plastic["Jp"] - 1).abs().max()) > 1e-3  # the clamp was active
    # Step 2 from s1 is the elastic step with E scaled by the hardening, then the clamp.
    h = torch.exp(snow.hardening * (1.0 - s1.plastic["Jp"]))
    q = Particles(x=s1.x, mass=p.mass, vol=p.vol, E=p.E * h, nu=p.nu, material=p.material, v=s1.v, F=s1.F, C=s1.C)
    e2 = Simulator(grid, [FixedCorotated()], **kw).rollout(q, 1).final
    s2 = sim.rollout(p, 1, state=s1).final
    Fc2, ratio2 = clamp_singular_values_3d(e2.F, 1 - snow.theta_c, 1 + snow.theta_s)
    assert float((s2.x - e2.x).abs().max()) <= 1e-14 and float((s2.F - Fc2).abs().max()) <= 1e-13
    assert torch.allclose(s2.plastic["Jp"], (s1.plastic["Jp"] * ratio2).clamp(snow.jp_min, snow.jp_max),
                          rtol=1e-13, atol=0)


class _FluidWithoutReset(Fluid):
    reset = Material.reset  # the fluid's stress, F left as the substep made it


def test_fluid_reset_in_3d_keeps_J_and_makes_F_isotropic():
    grid = Grid.cube(10)
    p = squeezed_body(grid, E=1e3)
    kw = dict(dt=2e-4, gravity=(0.0, -9.8, 0.0), walls=Walls.all("slip", 2))
    s = Simulator(grid, [Fluid()], **kw).rollout(p, 1).final
    raw = Simulator(grid, [_FluidWithoutReset()], **kw).rollout(p, 1).final
    eye = torch.eye(3, dtype=F64)
    J = det3(raw.F)
    assert float((s.F - torch.pow(J, 1 / 3)[:, None, None] * eye).abs().max()) <= 1e-14
    assert torch.allclose(det3(s.F), J, rtol=1e-13, atol=0)
    # More steps: F stays a multiple of I.
    s5 = Simulator(grid, [Fluid()], **kw).rollout(p, 5).final
    off = s5.F - torch.diag_embed(torch.diagonal(s5.F, dim1=1, dim2=2))
    assert float(off.abs().max()) == 0.0
    assert float((s5.F[:, 0, 0] - s5.F[:, 1, 1]).abs().max()) == 0.0
    assert float((s5.F[:, 0, 0] - s5.F[:, 2, 2]).abs().max()) == 0.0


@pytest.mark.parametrize("material", ["snow", "fluid"])
def test_3d_rollout_with_projection_or_reset_gradcheck(material):
    grid = Grid.cube(8)
    p = squeezed_body(grid, n=12, E=5e2)
    m = Snow() if material == "snow" else Fluid()
    sim = Simulator(grid, [m], dt=5e-4, gravity=(0.0, -2.0, 0.0), walls=Walls.all("slip", 2), dt_policy="ignore")
    x0, F0 = p.x.clone(), p.F.clone()
    target = torch.randn(p.n, 3, dtype=F64, generator=torch.Generator().manual_seed(11))

    def loss(x, F):
        q = Particles(x=x, mass=p.mass, vol=p.vol, E=p.E, nu=p.nu, material=p.material, v=p.v, F=F, C=p.C)
        s = sim.rollout(q, 3).final
        return (s.x * target).sum() + (s.F ** 2).sum()

    assert torch.autograd.gradcheck(loss, (x0.requires_grad_(), F0.requires_grad_()), eps=1e-7, atol=1e-6)
