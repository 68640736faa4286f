"""torch.func through the compiled ops (mpmtorch/ops/batching.py): vmap over a batch of F controls of a rollout's
loss equals a loop, torch.func.grad equals autograd, vmap(grad) equals a loop of autograd gradients; and each op's
batching rule against a loop of the op (float64)."""

from __future__ import annotations

import pytest
import torch
from torch.func import grad, vmap

from mpmtorch import FControl, FixedCorotated, Grid, NeoHookean, Particles, Simulator, Walls
from mpmtorch import g2p, kirchhoff_stress, p2g, p2g_mass

f64 = torch.float64
TOL = 1e-12
pytestmark = pytest.mark.usefixtures("one_thread")


def _body(n=48, seed=0):
    gen = torch.Generator().manual_seed(seed)
    x = 0.5 + 0.15 * (2 * torch.rand(n, 2, dtype=f64, generator=gen) - 1)
    p = Particles.uniform(x, density=1.0, vol_per_particle=1e-3, E=400.0, nu=0.3)
    p.v = torch.tensor([3.0, -2.0], dtype=f64).expand(n, 2).contiguous()  # into the slip walls
    return p


SIM = Simulator(Grid.square(16), [FixedCorotated(), NeoHookean()], dt=5e-4, gravity=(0.0, -9.8),
                walls=Walls.all("slip", 3), mass_threshold=1e-12, dt_policy="ignore")
BODY = _body()
STEPS = 30
TARGET = torch.tensor([0.7, 0.3], dtype=f64)


def rollout_loss(U: torch.Tensor) -> torch.Tensor:
    """The loss of a rollout under F controls U [2, N, 2, 2] (add mode, at steps 0 and 10)."""
    final = SIM.rollout(BODY, STEPS, FControl({0: U[0], 10: U[1]}, "add")).final
    return (final.x - TARGET).square().sum() + 0.1 * final.F.square().sum()


def _controls(batch: int, seed: int = 1) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return 0.05 * torch.randn(batch, 2, BODY.n, 2, 2, dtype=f64, generator=gen)


def _autograd(U):
    U = U.clone().requires_grad_()
    return torch.autograd.grad(rollout_loss(U), U)[0]


def test_vmap_of_a_rollout_loss_equals_a_loop():
    Us = _controls(4)
    got = vmap(rollout_loss)(Us)
    expected = torch.stack([rollout_loss(U) for U in Us])
    assert (got - expected).abs().max() <= TOL * expected.abs().max()


def test_func_grad_equals_autograd():
    U = _controls(1)[0]
    got = grad(rollout_loss)(U)
    assert (got - _autograd(U)).abs().max() <= TOL * _autograd(U).abs().max()


def test_vmap_of_grad_equals_a_loop_of_autograd():
    Us = _controls(3, seed=2)
    got = vmap(grad(rollout_loss))(Us)
    expected = torch.stack([_autograd(U) for U in Us])
    assert (got - expected).abs().max() <= TOL * expected.abs().max()


def test_each_op_batching_rule_equals_a_loop():
    gen = torch.Generator().manual_seed(4)
    B, n = 3, 20
    x = 0.5 + 0.2 * (2 * torch.rand(B, n, 2, dtype=f64, generator=gen) - 1)
    v = torch.randn(B, n, 2, dtype=f64, generator=gen)
    C = torch.randn(B, n, 2, 2, dtype=f64, generator=gen)
    F = torch.eye(2, dtype=f64) + 0.1 * torch.randn(B, n, 2, 2, dtype=f64, generator=gen)
    tau = torch.randn(B, n, 2, 2, dtype=f64, generator=gen)
    m, vol = torch.rand(n, dtype=f64, generator=gen) + 0.5, torch.rand(n, dtype=f64, generator=gen) + 0.5
    mu, lam = torch.full((n,), 10.0, dtype=f64), torch.full((n,), 20.0, dtype=f64)
    mat = torch.zeros(n, dtype=torch.int32)
    grid = ([0.0, 0.0], 1 / 16, [17, 17], 2)

    def check(fn, *args, in_dims):
        got = vmap(fn, in_dims=in_dims)(*args)
        loop = [fn(*[a[i] if d is not None else a for a, d in zip(args, in_dims)]) for i in range(B)]
        got = got if isinstance(got, tuple) else (got,)
        loop = [o if isinstance(o, tuple) else (o,) for o in loop]
        for k, g in enumerate(got):
            assert torch.equal(g, torch.stack([o[k] for o in loop]))

    check(lambda F: kirchhoff_stress(F, mu, lam, mat), F, in_dims=(0,))
    check(lambda x, v, C, t: p2g(x, v, C, t, m, vol, *grid, dt=1e-3), x, v, C, tau, in_dims=(0, 0, 0, 0))
    check(lambda x: p2g_mass(x, m, *grid), x, in_dims=(0,))
    grid_v = torch.randn(B, 17, 17, 2, dtype=f64, generator=gen)
    check(lambda gv, x: g2p(gv, x, grid[0], grid[1], grid[3]), grid_v, x, in_dims=(0, 0))
    # The gradients of each op under vmap (their backward ops' rules) against a loop of autograd.
    def stress_sum(F):
        return kirchhoff_stress(F, mu, lam, mat).square().sum()
    assert torch.equal(vmap(grad(stress_sum))(F), torch.stack([grad(stress_sum)(Fi) for Fi in F]))

    def p2g_sum(x):
        gm, gp = p2g(x, v[0], C[0], tau[0], m, vol, *grid, dt=1e-3)
        return gm.square().sum() + gp.square().sum()
    assert torch.equal(vmap(grad(p2g_sum))(x), torch.stack([grad(p2g_sum)(xi) for xi in x]))

    def g2p_sum(gv):
        vv, CC = g2p(gv, x[0], grid[0], grid[1], grid[3])
        return vv.square().sum() + CC.square().sum()
    assert torch.equal(vmap(grad(g2p_sum))(grid_v), torch.stack([grad(g2p_sum)(g) for g in grid_v]))
