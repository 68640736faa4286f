"""The stress fused into the substep (the substep_elastic op, issue #12): a rollout with the built-in materials runs
one op per step whose kernel evaluates the stress of F itself (before P2G, into scratch) and pulls dL/dtau back
through it inside the P2G VJP. It must give what the stress op followed by the substep op gives
(Simulator.fuse_stress = False), forward and gradients (the simulator fuses in 2D, in 3D without gradients, and in
3D with gradients where the fused backward decomposes F once: Simulator.fuses_stress), report an undefined stress as the stress op does, and gradcheck in float64 in 3D (the 2D
op is in the generic op tests of test_ops.py).
"""

from __future__ import annotations

import pytest
import torch

import mpmtorch
from mpmtorch import FControl, FixedCorotated, Fluid, Grid, NeoHookean, Particles, Simulator, SimulationError
from mpmtorch.ops import reference
from mpmtorch.ops.errors import InvalidMaterialError, UndefinedStressError
from mpmtorch.ops.params import SubstepParams
from mpmtorch.physics.simulator import fused_3d_backward_decomposes_once

from conftest import check_elastic_op_against_twin, min_particles_for_threads

pytestmark = pytest.mark.usefixtures("one_thread")

F64 = torch.float64


def body(dim: int, dtype, n: int = 150, seed: int = 0) -> tuple[Grid, Particles]:
    """A squashed elastic blob of three materials (fixed-corotated, neo-Hookean, fluid) with random v, C, F."""
    grid = Grid.square(16) if dim == 2 else Grid.cube(12)
    gen = torch.Generator().manual_seed(seed)
    x = 0.5 + 0.18 * (torch.rand(n, dim, generator=gen, dtype=F64) - 0.5)
    p = Particles.uniform(x.to(dtype), 1.0, grid.dx ** dim / 2 ** dim, 2e3, 0.3)
    p.material = torch.arange(n) % 3
    p.v = (0.3 * torch.randn(n, dim, generator=gen, dtype=F64)).to(dtype)
    p.C = (0.5 * torch.randn(n, dim, dim, generator=gen, dtype=F64)).to(dtype)
    p.F = (torch.eye(dim, dtype=F64) + 0.05 * torch.randn(n, dim, dim, generator=gen, dtype=F64)).to(dtype)
    return grid, p


def loss_and_grads(sim: Simulator, p: Particles, steps: int):
    """A loss of the final state and its gradients w.r.t. the initial x, E, nu, mass and a step-2 F control."""
    leaves = {k: getattr(p, k).detach().clone().requires_grad_(True) for k in ("x", "E", "nu", "mass")}
    q = Particles(**{k: getattr(p, k) for k in ("x", "mass", "vol", "E", "nu", "material")})
    for k, t in leaves.items():
        setattr(q, k, t)
    q.v, q.C, q.F = p.v, p.C, p.F
    dim = p.x.shape[1]
    U = torch.zeros(p.n, dim, dim, dtype=p.x.dtype, requires_grad=True)
    final = sim.rollout(q, steps, FControl({2: U}, mode="add")).final
    loss = (final.x * torch.linspace(0.5, 1.5, dim, dtype=p.x.dtype)).square().sum() + final.F.square().sum()
    grads = torch.autograd.grad(loss, [*leaves.values(), U])
    return final, loss.detach(), dict(zip([*leaves, "U"], grads))


# 3D with gradients only where the simulator fuses there (the CPU kernels with lanes): elsewhere it runs the two ops
# either way, so the comparison could not fail; the 3D fused op's gradients are also checked by the gradcheck and the
# reference comparison below.
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("dtype", [torch.float32, F64], ids=["float32", "float64"])
def test_fused_rollout_matches_stress_then_substep(dim, dtype):
    grid, p = body(dim, dtype)
    if dim == 3:
        # all fixed-corotated but every seventh particle: blocks in lanes (kept rotations) and blocks per particle
        p.material = torch.where(torch.arange(p.n) % 7 == 3, 1, 0)
        if not fused_3d_backward_decomposes_once(p.x.device):
            pytest.skip("these CPU kernels decompose F twice in a fused 3D backward: the simulator runs two ops")
    sim = Simulator(grid, [FixedCorotated(), NeoHookean(), Fluid()], dt=2e-4, gravity=(0.0, -9.8, 0.0)[:dim],
                    dt_policy="ignore")
    assert sim.fuses_stress(sim.prepare(p))
    fused = loss_and_grads(sim, p, 12)
    sim.fuse_stress = False
    unfused = loss_and_grads(sim, p, 12)
    # The same operations in the same order: equal up to the compiler's FMA contraction (exact at the baseline
    # level; the avx2 level contracts the two paths' expressions a little differently).
    rtol, atol = (1e-5, 1e-7) if dtype == torch.float32 else (1e-12, 1e-15)
    for a, b in zip((fused[0].x, fused[0].F), (unfused[0].x, unfused[0].F)):
        torch.testing.assert_close(a, b, rtol=rtol, atol=atol)
    torch.testing.assert_close(fused[1], unfused[1], rtol=rtol, atol=0)
    for name in fused[2]:
        g, h = fused[2][name], unfused[2][name]
        assert float((g - h).norm() / h.norm()) <= (1e-4 if dtype == torch.float32 else 1e-11), name


def test_where_the_step_fuses_the_stress():
    """2D: always (built-in, non-hardening materials); 3D: without gradients, and with them where the fused
    backward decomposes F once (elsewhere the two ops' saved stress spares the backward a second 3D rotation). A 3D
    rollout without gradients matches the two ops."""
    for dim in (2, 3):
        grid, p = body(dim, F64)
        sim = Simulator(grid, [FixedCorotated(), NeoHookean(), Fluid()], dt=2e-4, gravity=(0.0,) * dim,
                        dt_policy="ignore")
        b = sim.prepare(p)
        with torch.no_grad():
            assert sim.fuses_stress(b)
        assert sim.fuses_stress(b) == (dim == 2 or fused_3d_backward_decomposes_once(p.x.device))
        sim.fuse_stress = False
        assert not sim.fuses_stress(b)
    grid, p = body(3, F64)
    sim = Simulator(grid, [FixedCorotated(), NeoHookean(), Fluid()], dt=2e-4, gravity=(0.0, -9.8, 0.0),
                    dt_policy="ignore")
    with torch.no_grad():
        fused = sim.rollout(p, 12).final
        sim.fuse_stress = False
        unfused = sim.rollout(p, 12).final
    torch.testing.assert_close(fused.x, unfused.x, rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(fused.F, unfused.F, rtol=1e-12, atol=1e-15)


def test_fused_rollout_is_the_reference_rollout():
    """The compiled fused step against the reference backend's stress and substep (autograd), float64, 3D."""
    grid, p = body(3, F64, n=90, seed=4)
    results = []
    for backend in ("compiled", "reference"):
        sim = Simulator(grid, [FixedCorotated(), NeoHookean(), Fluid()], dt=2e-4, gravity=(0.0, -9.8, 0.0),
                        backend=backend, dt_policy="ignore")
        results.append(loss_and_grads(sim, p, 6))
    (fc, lc, gc), (fr, lr, gr) = results
    torch.testing.assert_close(fc.x, fr.x, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(lc, lr, rtol=1e-12, atol=0)
    for name in gc:
        assert float((gc[name] - gr[name]).norm() / gr[name].norm()) <= 1e-10, name


def _op_args(dim: int, n: int = 40, seed: int = 2):
    grid, p = body(dim, F64, n=n, seed=seed)
    mu, lam = mpmtorch.lame_parameters(p.E, p.nu)
    params = SubstepParams.build(grid.origin, grid.dx, grid.res, 2, 1e-3, (0.0, -9.8, 0.0)[:dim], 0.0, 1e-12,
                                 [1] * (2 * dim), [2] * (2 * dim), True)
    tensors = dict(x=p.x, v=p.v, C=p.C, F=p.F.contiguous(), mu=mu.contiguous(), lam=lam.contiguous(),
                   material=p.material.to(torch.int32).contiguous(), mass=p.mass, vol=p.vol)
    return tensors, params.args()


def test_gradcheck_substep_elastic_3d():
    tensors, tail = _op_args(3, n=24)
    check_elastic_op_against_twin(torch.ops.mpmtorch.substep_elastic, reference.substep_elastic, tensors, tail)


def _fixed_corotated_blocks(n: int) -> torch.Tensor:
    """Materials for the kept-rotation path: all fixed-corotated (blocks of 8 float32 or 4 float64 lanes in its
    stress pass keep their polar decomposition for the stress VJP) but particle 5 (neo-Hookean: its block runs per
    particle in both passes); n not a multiple of 8 leaves a part-filled last block."""
    material = torch.zeros(n, dtype=torch.int32)
    material[5] = 1
    return material


def test_gradcheck_substep_elastic_3d_with_kept_rotations():
    """The fused 3D backward's stress VJP reads the rotation its stress pass kept (csrc/cpu/stress_lanes.h,
    KeptRotations) for blocks all of fixed-corotated material: gradcheck, and the gradients of a random cotangent
    against the pure-torch twin's, float64. (Not check_elastic_op_against_twin: its 1e-12 bound on the outputs is
    for mixed bodies; the lanes' Jacobi rotation puts this body's C' 6.6e-13 from the twin's, as before the kept
    rotations.)"""
    tensors, tail = _op_args(3, n=27)
    tensors["material"] = _fixed_corotated_blocks(27)
    names = ("x", "v", "C", "F", "mu", "lam")
    leaves = [tensors[k].detach().clone().requires_grad_(True) for k in names]

    def args(ts):
        given = dict(zip(names, ts))
        return (*(given.get(k, tensors[k]) for k in tensors), *tail)

    assert torch.autograd.gradcheck(lambda *ts: torch.ops.mpmtorch.substep_elastic(*args(ts)), leaves, eps=1e-6,
                                    atol=1e-6, rtol=1e-5)
    out_c = torch.ops.mpmtorch.substep_elastic(*args(leaves))
    out_r = reference.substep_elastic(*args(leaves))
    cot = [torch.randn(o.shape, generator=torch.Generator().manual_seed(5 + i), dtype=F64) for i, o in enumerate(out_c)]
    for name, a, b in zip(names, torch.autograd.grad(out_c, leaves, cot), torch.autograd.grad(out_r, leaves, cot)):
        assert float((a - b).norm() / b.norm()) <= 1e-10, name


@pytest.mark.parametrize("dtype", [torch.float32, F64], ids=["float32", "float64"])
def test_kept_rotations_give_the_two_ops_gradients_and_any_thread_counts_bits(dtype):
    """3D: substep_elastic's gradients (kept rotations) against the stress op then the substep op (whose backward
    decomposes F again), and with 2 threads the same bits as with 1 (enough particles for the op to use them)."""
    n = min_particles_for_threads() + 203
    tensors, tail = _op_args(3, n=n, seed=7)
    tensors["material"] = _fixed_corotated_blocks(n)
    tensors = {k: (t.to(dtype) if t.is_floating_point() else t) for k, t in tensors.items()}
    names = ("x", "v", "C", "F", "mu", "lam", "mass", "vol")

    def grads(fused: bool, threads: int):
        torch.set_num_threads(threads)
        leaves = {k: tensors[k].detach().clone().requires_grad_(True) for k in names}
        if fused:
            out = torch.ops.mpmtorch.substep_elastic(leaves["x"], leaves["v"], leaves["C"], leaves["F"], leaves["mu"],
                                                     leaves["lam"], tensors["material"], leaves["mass"],
                                                     leaves["vol"], *tail)
        else:
            tau = mpmtorch.kirchhoff_stress(leaves["F"], leaves["mu"], leaves["lam"], tensors["material"])
            out = torch.ops.mpmtorch.substep(leaves["x"], leaves["v"], leaves["C"], leaves["F"], tau, leaves["mass"],
                                             leaves["vol"], *tail)
        cot = [torch.randn(o.shape, generator=torch.Generator().manual_seed(11 + i), dtype=F64).to(dtype)
               for i, o in enumerate(out)]
        return torch.autograd.grad(out, list(leaves.values()), cot)

    fused_1t, fused_2t, two_ops = grads(True, 1), grads(True, 2), grads(False, 1)
    torch.set_num_threads(1)
    tol = 1e-4 if dtype == torch.float32 else 1e-11
    for name, a, b, c in zip(names, fused_1t, fused_2t, two_ops):
        assert torch.equal(a, b), name
        assert float((a - c).norm() / c.norm()) <= tol, name


@pytest.mark.parametrize("dim", [2, 3])
def test_undefined_stress_is_named_like_the_stress_op(dim):
    tensors, tail = _op_args(dim)
    F = tensors["F"].clone()
    F[7] = -F[7]  # J <= 0 (odd dimension: det flips; even: flip one row)
    if dim == 2:
        F[7, 0] = -F[7, 0]
    material = tensors["material"].clone()
    material[7] = 1  # neo-Hookean: undefined at J <= 0
    with pytest.raises(UndefinedStressError) as info:
        mpmtorch.substep_elastic(*{**tensors, "F": F.contiguous(), "material": material}.values(), *tail)
    assert (info.value.op, info.value.argument, info.value.index) == ("mpmtorch.substep_elastic", "F", 7)
    material = tensors["material"].clone()
    material[11] = 9
    with pytest.raises(InvalidMaterialError) as info:
        mpmtorch.substep_elastic(*{**tensors, "material": material}.values(), *tail)
    assert (info.value.argument, info.value.index) == ("material", 11)


def test_simulator_names_the_step_of_an_undefined_fused_stress():
    grid, p = body(2, F64)
    p.material = torch.ones(p.n, dtype=torch.int64)  # all neo-Hookean
    F = p.F.clone()
    F[5, 0] = -F[5, 0]
    p.F = F
    sim = Simulator(grid, [FixedCorotated(), NeoHookean()], dt=2e-4, dt_policy="ignore")
    with pytest.raises(SimulationError, match=r"step 0: .*particle 5"):
        sim.rollout(p, 3)
