"""Stretches of steps as one op (the rollout_elastic op, issue #12): a rollout whose steps need nothing in Python
between them runs each stretch as one op and one autograd node. It must give the bits of the steps one by one
(Simulator.batch_steps = False), forward and gradients, cut its stretches wherever something happens between steps
(controls, kept and recorded steps, on_step, checks), name a failing step as the step-by-step rollout does, and
gradcheck in float64 against its pure-torch twin.
"""

from __future__ import annotations

import pytest
import torch

import mpmtorch
from mpmtorch import FControl, FixedCorotated, Fluid, Grid, MaterialControl, NeoHookean, Particles, SimulationError
from mpmtorch import Simulator
from mpmtorch.ops import reference
from mpmtorch.ops.errors import OutOfGridError, UndefinedStressError
from mpmtorch.ops.params import SubstepParams
from mpmtorch.physics import simulator as simulator_module

from conftest import check_elastic_op_against_twin

pytestmark = pytest.mark.usefixtures("one_thread")

F64 = torch.float64


def body(dim: int, dtype, n: int = 120, seed: int = 0) -> tuple[Grid, Particles]:
    """An elastic blob of two materials (fixed-corotated, neo-Hookean) with random v, C, F. (Not the fluid: its F reset
    runs in torch after every step, so its rollouts run step by step.)"""
    grid = Grid.square(16) if dim == 2 else Grid.cube(12)
    gen = torch.Generator().manual_seed(seed)
    x = 0.5 + 0.18 * (torch.rand(n, dim, generator=gen, dtype=F64) - 0.5)
    p = Particles.uniform(x.to(dtype), 1.0, grid.dx ** dim / 2 ** dim, 2e3, 0.3)
    p.material = torch.arange(n) % 2
    p.v = (0.3 * torch.randn(n, dim, generator=gen, dtype=F64)).to(dtype)
    p.C = (0.5 * torch.randn(n, dim, dim, generator=gen, dtype=F64)).to(dtype)
    p.F = (torch.eye(dim, dtype=F64) + 0.05 * torch.randn(n, dim, dim, generator=gen, dtype=F64)).to(dtype)
    return grid, p


def simulator(grid: Grid, **kw) -> Simulator:
    dim = grid.dim
    return Simulator(grid, [FixedCorotated(), NeoHookean()], dt=2e-4, gravity=(0.0, -9.8, 0.0)[:dim],
                     dt_policy="ignore", **kw)


class CountingOps:
    """Counts the simulator's calls of the multi-step op and of the one-step op while active."""

    def __init__(self):
        self.calls = {"rollout_elastic": 0, "substep_elastic": 0}

    def __enter__(self):
        self._saved = {}
        for name in self.calls:
            attr = f"{name}_with"
            original = getattr(simulator_module, attr)
            self._saved[attr] = original

            def counted(*args, _name=name, _original=original, **kwargs):
                self.calls[_name] += 1
                return _original(*args, **kwargs)

            setattr(simulator_module, attr, counted)
        return self

    def __exit__(self, *exc):
        for attr, original in self._saved.items():
            setattr(simulator_module, attr, original)


def loss_and_grads(sim: Simulator, p: Particles, steps: int, controls_at=(2,), **rollout_kw):
    """A loss of the final state and its gradients w.r.t. the initial x, v, E, nu, mass and F controls."""
    leaves = {k: getattr(p, k).detach().clone().requires_grad_(True) for k in ("x", "E", "nu", "mass")}
    q = Particles(**{k: getattr(p, k) for k in ("x", "mass", "vol", "E", "nu", "material")})
    for k, t in leaves.items():
        setattr(q, k, t)
    dim = p.x.shape[1]
    v0 = p.v.detach().clone().requires_grad_(True)
    q.v, q.C, q.F = v0, p.C, p.F
    U = {t: torch.zeros(p.n, dim, dim, dtype=p.x.dtype, requires_grad=True) for t in controls_at}
    out = sim.rollout(q, steps, FControl(U, mode="add"), **rollout_kw)
    final = out.final
    loss = (final.x * torch.linspace(0.5, 1.5, dim, dtype=p.x.dtype)).square().sum() + final.F.square().sum() + \
        (final.v * final.C.sum(-1)).sum()
    grads = torch.autograd.grad(loss, [*leaves.values(), v0, *U.values()])
    return out, loss.detach(), dict(zip([*leaves, "v", *(f"U{t}" for t in U)], grads))


@pytest.mark.parametrize("dtype", [torch.float32, F64], ids=["float32", "float64"])
def test_stretches_give_the_bits_of_single_steps(dtype):
    """2D with gradients: F controls at steps 0, 5 and 9 cut 14 steps into 3 stretches (0-4, 5-8, 9-13). The final
    state, the loss and the gradients w.r.t. the state and the controls are bitwise those of 14 single steps. The
    gradients w.r.t. the parameters every step reads (E, nu, mass) sum one term per step: autograd adds each
    stretch's sum where it added each step's term, so they agree to rounding; with one stretch, bitwise."""
    grid, p = body(2, dtype)
    sim = simulator(grid)
    assert sim.batches_steps(sim.prepare(p), sim.initial_state(p))
    for controls_at, n_stretches in (((0, 5, 9), 3), ((0,), 1)):
        sim.batch_steps = True
        with CountingOps() as counts:
            batched = loss_and_grads(sim, p, 14, controls_at=controls_at)
        assert counts.calls == {"rollout_elastic": n_stretches, "substep_elastic": 0}
        sim.batch_steps = False
        with CountingOps() as counts:
            single = loss_and_grads(sim, p, 14, controls_at=controls_at)
        assert counts.calls == {"rollout_elastic": 0, "substep_elastic": 14}
        for field in ("x", "v", "C", "F"):
            assert torch.equal(getattr(batched[0].final, field), getattr(single[0].final, field)), field
        assert torch.equal(batched[1], single[1])
        for name in single[2]:
            a, b = batched[2][name], single[2][name]
            if name in ("E", "nu", "mass") and n_stretches > 1:
                assert float((a - b).norm() / b.norm()) <= (1e-6 if dtype == torch.float32 else 1e-14), name
            else:
                assert torch.equal(a, b), (controls_at, name)


def test_3d_rollout_without_gradients_runs_one_op():
    grid, p = body(3, F64)
    sim = simulator(grid)
    with torch.no_grad(), CountingOps() as counts:
        batched = sim.rollout(p, 10).final
    assert counts.calls == {"rollout_elastic": 1, "substep_elastic": 0}
    sim.batch_steps = False
    with torch.no_grad():
        single = sim.rollout(p, 10).final
    for field in ("x", "v", "C", "F"):
        assert torch.equal(getattr(batched, field), getattr(single, field)), field


def test_stretches_end_where_something_happens_between_steps():
    grid, p = body(2, F64)
    sim = simulator(grid)
    cases = [
        (dict(keep=[4, 7]), 3),  # 0-3, 4-6, 7-11
        (dict(record_every=5), 3),  # 0-4, 5-9, 10-11
        (dict(checkpoint_every=4), 0),  # checkpointed segments: step by step inside them
        (dict(on_step=lambda t, s: None), 0),
    ]
    for kw, n_ops in cases:
        with CountingOps() as counts:
            out, loss, grads = loss_and_grads(sim, p, 12, controls_at=(0,), **kw)
        assert counts.calls["rollout_elastic"] == n_ops, kw
        sim.batch_steps = False
        ref_out, ref_loss, ref_grads = loss_and_grads(sim, p, 12, controls_at=(0,), **kw)
        sim.batch_steps = True
        assert torch.equal(loss, ref_loss), kw
        for t in ref_out.states:
            assert torch.equal(out.states[t].x, ref_out.states[t].x), (kw, t)
        assert out.frame_steps == ref_out.frame_steps
        for a, b in zip(out.frames, ref_out.frames):
            assert torch.equal(a, b)
        for name in ref_grads:
            a, b = grads[name], ref_grads[name]
            if name in ("E", "nu", "mass") and n_ops > 1:  # summed per stretch (see the test above)
                assert float((a - b).norm() / b.norm()) <= 1e-14, (kw, name)
            else:
                assert torch.equal(a, b), (kw, name)
    # Per-step checks (out_of_domain='error' reads positions after every step) and torch-side work (snow's
    # plasticity, the fluid's F reset) run step by step.
    assert not simulator(grid, out_of_domain="error").batches_steps(sim.prepare(p), sim.initial_state(p))
    q = Particles.uniform(p.x, 1.0, p.vol[0].item(), 2e3, 0.3)
    for material in (mpmtorch.Snow(), Fluid()):
        other = Simulator(grid, [material], dt=2e-4, dt_policy="ignore")
        assert not other.batches_steps(other.prepare(q), other.initial_state(q)), material


def test_a_material_control_cuts_its_stretch_and_acts():
    """A body control (E per particle from step 3) acts at its step inside a batched rollout as step by step."""
    grid, p = body(2, F64)
    sim = simulator(grid)
    s = torch.full((p.n, 2), 0.3, dtype=F64, requires_grad=True)  # log E / E0 and the nu logit shift
    results = []
    for batch in (True, False):
        sim.batch_steps = batch
        control = MaterialControl(p.E, p.nu, {3: s})
        final = sim.rollout(p, 8, control).final
        (g,) = torch.autograd.grad(final.x.square().sum(), [s])
        results.append((final.x.detach(), g))
    assert torch.equal(results[0][0], results[1][0])
    assert torch.equal(results[0][1], results[1][1])


def _op_args(dim: int, n: int = 24, seed: int = 2):
    grid, p = body(dim, F64, n=n, seed=seed)
    mu, lam = mpmtorch.lame_parameters(p.E, p.nu)
    params = SubstepParams.build(grid.origin, grid.dx, grid.res, 2, 1e-3, (0.0, -9.8, 0.0)[:dim], 0.0, 1e-12,
                                 [1] * (2 * dim), [2] * (2 * dim), True)
    tensors = dict(x=p.x, v=p.v, C=p.C, F=p.F.contiguous(), mu=mu.contiguous(), lam=lam.contiguous(),
                   material=p.material.to(torch.int32).contiguous(), mass=p.mass, vol=p.vol)
    return tensors, params


@pytest.mark.parametrize("dim", [2, 3])
def test_gradcheck_rollout_elastic_against_its_twin(dim):
    tensors, params = _op_args(dim)
    check_elastic_op_against_twin(torch.ops.mpmtorch.rollout_elastic, reference.rollout_elastic, tensors,
                                  (*params.args(), 3))


def test_the_op_is_its_steps_and_zero_steps_copy():
    tensors, params = _op_args(2)
    steps = mpmtorch.rollout_elastic(*tensors.values(), *params.args(), steps=4)
    x, v, C, F = tensors["x"], tensors["v"], tensors["C"], tensors["F"]
    for _ in range(4):
        x, v, C, F = mpmtorch.substep_elastic(x, v, C, F, *(tensors[k] for k in ("mu", "lam", "material", "mass",
                                                                                   "vol")), *params.args())
    for a, b in zip(steps, (x, v, C, F)):
        assert torch.equal(a, b)
    zero = mpmtorch.rollout_elastic(*tensors.values(), *params.args(), steps=0)
    for a, name in zip(zero, ("x", "v", "C", "F")):
        assert torch.equal(a, tensors[name]) and a.data_ptr() != tensors[name].data_ptr()
    with pytest.raises(ValueError, match="steps must be an int >= 0, got -1"):
        mpmtorch.rollout_elastic(*tensors.values(), *params.args(), steps=-1)
    with pytest.raises(ValueError, match="steps must be >= 0, got -2"):
        torch.ops.mpmtorch.rollout_elastic(*tensors.values(), *params.args(), -2)


def test_opcheck_rollout_elastic():
    tensors, params = _op_args(2, n=12)
    args = (*(t.detach().clone().requires_grad_(t.is_floating_point()) for t in tensors.values()), *params.args(), 2)
    torch.library.opcheck(torch.ops.mpmtorch.rollout_elastic.default, args)


def test_a_failing_step_is_named_as_step_by_step():
    """The op names the failing step; the function raises that step's typed error; the simulator's error names the
    rollout step and carries that step's input state, as without stretches."""
    tensors, params = _op_args(2)
    F = tensors["F"].clone()
    F[7, 0] = -F[7, 0]  # J <= 0
    material = tensors["material"].clone()
    material[7] = 1  # neo-Hookean: undefined at J <= 0
    bad = {**tensors, "F": F.contiguous(), "material": material}
    with pytest.raises(ValueError, match=r"mpmtorch.rollout_elastic: step 0 of 3: "):
        torch.ops.mpmtorch.rollout_elastic(*bad.values(), *params.args(), 3)
    with pytest.raises(UndefinedStressError) as info:
        mpmtorch.rollout_elastic(*bad.values(), *params.args(), steps=3)
    assert (info.value.argument, info.value.index) == ("F", 7)
    assert "at step 0 of the 3 steps of mpmtorch.rollout_elastic" in info.value.__notes__
    # A lone particle flying out of the grid (no walls, no position clamp: the kernels refuse it) at step 5 of 10.
    grid, p = body(2, F64)
    p.material = torch.zeros(p.n, dtype=torch.int64)  # fixed-corotated: defined for every F
    p.C, p.v = torch.zeros_like(p.C), torch.zeros_like(p.v)
    p.x = p.x.clone()
    p.x[3] = torch.tensor([0.5, 0.08], dtype=F64)
    p.v[3] = torch.tensor([0.0, -10.0], dtype=F64)
    unclamped = SubstepParams.build(grid.origin, grid.dx, grid.res, 2, 1e-3, (0.0, 0.0), 0.0, 1e-12, [0] * 4,
                                    [2] * 4, False)
    mu, lam = mpmtorch.lame_parameters(p.E, p.nu)
    args = (p.x, p.v, p.C, p.F.contiguous(), mu, lam, p.material.to(torch.int32), p.mass, p.vol)
    with pytest.raises(OutOfGridError) as info:
        mpmtorch.ops.rollout_elastic_with(*args, unclamped, 10)
    assert info.value.index == 3
    assert info.value.__notes__ == ["at step 5 of the 10 steps of mpmtorch.rollout_elastic"]


def test_simulator_names_the_step_of_a_failure_inside_a_stretch():
    grid, p = body(2, F64)
    p.material = torch.ones(p.n, dtype=torch.int64)  # all neo-Hookean
    sim = Simulator(grid, [FixedCorotated(), NeoHookean()], dt=2e-4, dt_policy="ignore")
    # Crush particle 5 at step 4 through an F control that flips its first row (J <= 0): the stretch 4-9 fails in
    # its first step.
    U = torch.zeros(p.n, 2, 2, dtype=F64)
    U[5] = torch.diag(torch.tensor([-2.0, 0.0], dtype=F64))
    for batch in (True, False):
        sim.batch_steps = batch
        with pytest.raises(SimulationError, match=r"step 4: .*particle 5") as info:
            sim.rollout(p, 10, FControl({4: U}, mode="add"))
        assert info.value.step == 4
