"""Correctness of the core ops: compiled kernels against their pure-torch twins, gradients, op registration,
conservation and exactness properties, determinism across thread counts, materials and empty inputs.

Ops: p2g, g2p, p2g_mass, kirchhoff_stress, substep, substep_elastic, each reached through the public function
(``mpmtorch.<op>(..., backend=...)``) and directly (``torch.ops.mpmtorch.<op>`` against ``mpmtorch.ops.reference.<op>``).
"""

from __future__ import annotations

import math

import pytest
import torch
from torch.library import opcheck

import mpmtorch
from mpmtorch.ops import reference
from mpmtorch.ops.stencil import inertia_inv_scale, width

from conftest import (
    DEVICES,
    DTYPES,
    GRID_ODD,
    GRID_SMALL,
    ORDERS,
    Grid,
    assert_close,
    backward_args,
    device_or_skip,
    forward_kwargs,
    face_xi,
    make_particles,
    min_particles_for_threads,
    node_xi,
    random_like,
    random_xi,
)

OPS = ["p2g", "g2p", "p2g_mass", "kirchhoff_stress", "substep", "substep_elastic"]
ENTRIES = ["public", "ops"]
GRIDS = {"small": GRID_SMALL, "odd": GRID_ODD}

# Differentiable tensor inputs of each op, in signature order (kirchhoff_stress's material ids are not).
DIFF_INPUTS = {
    "p2g": ("x", "v", "C", "stress", "mass", "vol"),
    "g2p": ("grid_v", "x"),
    "p2g_mass": ("x", "mass"),
    "kirchhoff_stress": ("F", "mu", "lam"),
    "substep": ("x", "v", "C", "F", "stress", "mass", "vol"),
    "substep_elastic": ("x", "v", "C", "F", "mu", "lam", "mass", "vol"),
}

DT = 1e-3
# Sticky low wall on axis 0, slip walls on axis 1 and the high side of axis 0: every grid-update branch runs.
SUBSTEP_WALLS = dict(gravity=[0.3, -9.8], drag=0.5, mass_threshold=1e-9, wall_kind=[2, 1, 1, 1],
                     wall_band=[2, 2, 2, 1])


pytestmark = pytest.mark.usefixtures("one_thread")


# ------------------------------------------------------------------------------------------------ op table


def op_inputs(op: str, ps, grid: Grid, order: int, seed: int = 0, clamp: bool = False):
    """(tensors, params): the op's tensor inputs by name, in signature order, and its trailing non-tensor args."""
    origin, dx, res = list(grid.origin), grid.dx, list(grid.res)
    if op == "p2g":
        return dict(x=ps.x, v=ps.v, C=ps.C, stress=ps.stress, mass=ps.mass, vol=ps.vol), (origin, dx, res, order, DT)
    if op == "g2p":
        gen = torch.Generator().manual_seed(seed + 7)
        grid_v = torch.randn(*res, 2, generator=gen, dtype=torch.float64).to(ps.x)
        return dict(grid_v=grid_v, x=ps.x), (origin, dx, order)
    if op == "p2g_mass":
        return dict(x=ps.x, mass=ps.mass), (origin, dx, res, order)
    if op == "kirchhoff_stress":
        return _stress_inputs(ps), ()
    if op == "substep_elastic":
        w = SUBSTEP_WALLS
        stress = _stress_inputs(ps)
        return (dict(x=ps.x, v=ps.v, C=ps.C, F=stress["F"], mu=ps.mu, lam=ps.lam, material=stress["material"],
                     mass=ps.mass, vol=ps.vol),
                (origin, dx, res, order, DT, w["gravity"], w["drag"], w["mass_threshold"], w["wall_kind"],
                 w["wall_band"], clamp, 1))
    if op == "substep":
        w = SUBSTEP_WALLS
        return (dict(x=ps.x, v=ps.v, C=ps.C, F=ps.F, stress=ps.stress, mass=ps.mass, vol=ps.vol),
                (origin, dx, res, order, DT, w["gravity"], w["drag"], w["mass_threshold"], w["wall_kind"],
                 w["wall_band"], clamp, 1))
    raise AssertionError(op)


def _stress_inputs(ps) -> dict:
    """F, mu, lam and material ids for the stress: every 4th F is inverted (det F < 0). Neo-Hookean is undefined for
    J <= 0 (tested separately), so those particles are fixed-corotated or fluid."""
    F = ps.F.clone()
    F[::4, 0, :] = -F[::4, 0, :]
    J = torch.linalg.det(F.double())
    material = torch.where((ps.material == 1) & (J <= 0.05), (torch.arange(ps.n, device=F.device) % 2) * 2,
                           ps.material)
    return dict(F=F.contiguous(), mu=ps.mu, lam=ps.lam, material=material.to(torch.int32).contiguous())


def call(op: str, entry: str, backend: str, tensors: dict, params: tuple) -> tuple:
    args = (*tensors.values(), *params)
    if entry == "public":
        out = getattr(mpmtorch, op)(*args, backend=backend)
    elif backend == "compiled":
        out = getattr(torch.ops.mpmtorch, op)(*args)
    else:
        out = getattr(reference, op)(*args)
    return out if isinstance(out, tuple) else (out,)


def forward_backward(op, entry, backend, tensors, params, cot_seed=1):
    """Outputs, and the gradients of a random weighted sum of them w.r.t. every differentiable input."""
    leaves = {k: (t.detach().clone().requires_grad_(True) if k in DIFF_INPUTS[op] else t) for k, t in tensors.items()}
    out = call(op, entry, backend, leaves, params)
    cots = random_like(out, cot_seed)
    diff = [leaves[k] for k in DIFF_INPUTS[op]]
    # Only outputs in the graph take a cotangent (all of them, see test_empty_input_keeps_graph).
    live = [(o, c) for o, c in zip(out, cots) if o.requires_grad]
    if live:
        grads = torch.autograd.grad([o for o, _ in live], diff, [c for _, c in live], allow_unused=True)
    else:
        grads = [None] * len(diff)
    grads = [torch.zeros_like(d) if g is None else g for g, d in zip(grads, diff)]
    return [o.detach() for o in out], dict(zip(DIFF_INPUTS[op], grads))


# ------------------------------------------------------------------------------------------------ compiled vs reference


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
@pytest.mark.parametrize("order", ORDERS, ids=["quadratic", "cubic"])
@pytest.mark.parametrize("kind", ["random", "adversarial"])
@pytest.mark.parametrize("grid_name", list(GRIDS))
@pytest.mark.parametrize("entry", ENTRIES)
@pytest.mark.parametrize("op", OPS)
def test_compiled_matches_reference(op, entry, grid_name, kind, order, dtype, device):
    device = device_or_skip(device)
    grid = GRIDS[grid_name]
    ps = make_particles(n=96, grid=grid, order=order, dtype=dtype, device=device, seed=3, kind=kind)
    tensors, params = op_inputs(op, ps, grid, order)
    out_c, grad_c = forward_backward(op, entry, "compiled", tensors, params)
    out_r, grad_r = forward_backward(op, entry, "reference", tensors, params)
    for i, (a, b) in enumerate(zip(out_c, out_r)):
        assert_close(a, b, dtype, what=f"{op} output {i}")
    for name in DIFF_INPUTS[op]:
        assert_close(grad_c[name], grad_r[name], dtype, what=f"{op} grad_{name}")


OUTPUTS = {"p2g": 2, "g2p": 2, "p2g_mass": 1, "kirchhoff_stress": 1, "substep": 4, "substep_elastic": 4}


@pytest.mark.parametrize("used", range(4))
@pytest.mark.parametrize("op", ["p2g", "g2p", "substep"])
def test_backward_with_one_output_used(op, used):
    """Autograd hands None for unused outputs; the backward ops must treat it as zero."""
    if used >= OUTPUTS[op]:
        pytest.skip(f"{op} has {OUTPUTS[op]} outputs")
    ps = make_particles(n=40, grid=GRID_SMALL, order=2, seed=6)
    tensors, params = op_inputs(op, ps, GRID_SMALL, 2)
    grads = {}
    for backend in mpmtorch.BACKENDS:
        leaves = {k: (t.clone().requires_grad_(True) if k in DIFF_INPUTS[op] else t) for k, t in tensors.items()}
        out = call(op, "public", backend, leaves, params)
        (cot,) = random_like([out[used]])
        diff = [leaves[k] for k in DIFF_INPUTS[op]]
        g = torch.autograd.grad(out[used], diff, cot, allow_unused=True)
        grads[backend] = [torch.zeros_like(d) if gi is None else gi for gi, d in zip(g, diff)]
    for name, a, b in zip(DIFF_INPUTS[op], grads["compiled"], grads["reference"]):
        assert_close(a, b, torch.float64, what=f"{op} output {used} only: grad_{name}")


@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
@pytest.mark.parametrize("order", ORDERS, ids=["quadratic", "cubic"])
def test_substep_clamp_matches_reference(order, dtype):
    """Particles pushed out of the valid region are clamped the same way, with the same zero gradient."""
    grid = GRID_SMALL
    ps = make_particles(grid=grid, order=order, dtype=dtype, kind="edges", seed=5)
    xi = (ps.x.double() - torch.tensor(grid.origin, dtype=torch.float64)) / grid.dx
    lo, hi = grid.valid_range(order)
    # The edge particles start outside the clamp box (it is shrunk by 1e-3 cells), so any outward velocity clamps.
    centre = torch.tensor([(lo + hi[0]) / 2, (lo + hi[1]) / 2], dtype=torch.float64)
    ps.v = (torch.sign(xi - centre) * 0.05 * grid.dx / DT).to(dtype)
    ps.C = ps.C * 0
    tensors, params = op_inputs("substep", ps, grid, order, clamp=True)
    params = params[:5] + ([0.0, 0.0], 0.0, 1e-9, [0, 0, 0, 0], [0, 0, 0, 0], True, 1)
    out_c, grad_c = forward_backward("substep", "ops", "compiled", tensors, params)
    out_r, grad_r = forward_backward("substep", "ops", "reference", tensors, params)
    x_new = out_c[0].double()
    xi_new = (x_new - torch.tensor(grid.origin, dtype=torch.float64)) / grid.dx
    assert bool(((xi_new >= lo) & (xi_new < torch.tensor(hi, dtype=torch.float64))).all()), "clamped x left the grid"
    assert not torch.equal(out_c[0], tensors["x"] + DT * out_c[1]), "no particle was clamped"
    if dtype == torch.float64:
        for i, (a, b) in enumerate(zip(out_c, out_r)):
            assert_close(a, b, dtype, what=f"substep(clamp) output {i}")
        for name in DIFF_INPUTS["substep"]:
            assert_close(grad_c[name], grad_r[name], dtype, what=f"substep(clamp) grad_{name}")
        return
    # float32: the gradients here cancel terms ~1e4 times larger than the result (D^-1 v dw/dx), so compare each
    # backend's error against the float64 answer for the same inputs: the kernel must be as accurate as the twin.
    tensors64 = {k: (t.double() if t.is_floating_point() else t) for k, t in tensors.items()}
    out_t, grad_t = forward_backward("substep", "ops", "reference", tensors64, params)
    pairs = [(f"output {i}", c, r, t) for i, (c, r, t) in enumerate(zip(out_c, out_r, out_t))]
    pairs += [(f"grad_{k}", grad_c[k], grad_r[k], grad_t[k]) for k in DIFF_INPUTS["substep"]]
    for what, c, r, t in pairs:
        err_c = float((c.double() - t).abs().max())
        err_r = float((r.double() - t).abs().max())
        floor = 1e-6 * float(t.abs().max())
        assert err_c <= 4 * err_r + floor, f"substep(clamp) {what}: float32 error {err_c:.2e}, reference {err_r:.2e}"


@pytest.mark.parametrize("order", ORDERS, ids=["quadratic", "cubic"])
@pytest.mark.parametrize("op", OPS)
def test_public_functions_use_the_registered_autograd(op, order):
    """The public functions and the simulator's substep_with go through the one autograd registration of
    torch.ops.mpmtorch.* (csrc/autograd.cpp): bit-identical outputs and gradients, and the same grad_fn."""
    from mpmtorch.ops.functions import substep_with
    from mpmtorch.ops.params import SubstepParams

    if op == "kirchhoff_stress" and order == 3:
        pytest.skip("kirchhoff_stress has no spline order")
    ps = make_particles(n=64, grid=GRID_SMALL, order=order, kind="mixed", seed=13)
    tensors, params = op_inputs(op, ps, GRID_SMALL, order)
    out_ops, grad_ops = forward_backward(op, "ops", "compiled", tensors, params)
    out_pub, grad_pub = forward_backward(op, "public", "compiled", tensors, params)
    for i, (a, b) in enumerate(zip(out_pub, out_ops)):
        assert torch.equal(a, b), f"{op} output {i}"
    for name in DIFF_INPUTS[op]:
        assert torch.equal(grad_pub[name], grad_ops[name]), f"{op} grad_{name}"
    leaves = {k: (t.detach().clone().requires_grad_(True) if k in DIFF_INPUTS[op] else t) for k, t in tensors.items()}
    via_ops = call(op, "ops", "compiled", leaves, params)
    via_public = call(op, "public", "compiled", leaves, params)
    assert type(via_ops[0].grad_fn) is type(via_public[0].grad_fn)
    if op == "substep":
        out = substep_with(*leaves.values(), SubstepParams.build(*params))
        for i, (a, b) in enumerate(zip(out, out_ops)):
            assert torch.equal(a.detach(), b), f"substep_with output {i}"


# ------------------------------------------------------------------------------------------------ gradcheck


# Finite differences: the quadratic B-spline is only C1 at its knots (cell faces), so there the central difference
# itself is off by O(eps * jump of w'') (checked: the gap shrinks linearly with eps, the analytical value is fixed).
# The jump is scaled by D^-1 dw/dx ~ 1e3 in C, so lattice points get eps = 1e-8 and atol = 1e-3 (~1e-6 of the largest
# Jacobian entry). Random positions are checked tightly.
GRADCHECK_TOL = {"random": dict(eps=1e-6, atol=1e-7, rtol=1e-6), "lattice": dict(eps=1e-8, atol=1e-3, rtol=1e-5)}


def _gradcheck_set(op, order, kind, seed=11, clamp=False):
    grid = GRID_SMALL
    if kind == "random":
        ps = make_particles(n=16, grid=grid, order=order, seed=seed)
    else:
        # Nodes and faces (where the stencil base changes), away from the edges so that x +- eps stays inside.
        gen = torch.Generator().manual_seed(seed)
        lattice = torch.cat([node_xi(grid, order, inset=0.01), face_xi(grid, order, inset=0.01)])
        pick = lattice[torch.randperm(lattice.shape[0], generator=gen)[:16]]
        ps = make_particles(grid.to_world(pick), grid=grid, order=order, seed=seed)
    return op_inputs(op, ps, grid, order, seed=seed, clamp=clamp)


@pytest.mark.parametrize("kind", ["random", "lattice"])
@pytest.mark.parametrize("order", ORDERS, ids=["quadratic", "cubic"])
@pytest.mark.parametrize("op", OPS)
def test_gradcheck(op, order, kind):
    if op == "kirchhoff_stress" and (order == 3 or kind == "lattice"):
        pytest.skip("kirchhoff_stress does not depend on positions or the spline order")
    tensors, params = _gradcheck_set(op, order, kind)
    names = DIFF_INPUTS[op]
    fixed = {k: t for k, t in tensors.items() if k not in names}

    def fn(*diff):
        t = dict(zip(names, diff))
        t.update(fixed)
        ordered = {k: t[k] for k in tensors}
        return call(op, "ops", "compiled", ordered, params)

    inputs = tuple(tensors[k].detach().clone().requires_grad_(True) for k in names)
    assert torch.autograd.gradcheck(fn, inputs, **GRADCHECK_TOL[kind])


@pytest.mark.parametrize("order", ORDERS, ids=["quadratic", "cubic"])
def test_gradcheck_substep_clamped(order):
    grid = GRID_SMALL
    ps = make_particles(grid=grid, order=order, kind="edges", seed=2)
    lo, hi = grid.valid_range(order)
    xi = (ps.x - torch.tensor(grid.origin, dtype=torch.float64)) / grid.dx
    centre = torch.tensor([(lo + hi[0]) / 2, (lo + hi[1]) / 2], dtype=torch.float64)
    # Move the particles ~0.01 cells inside (and the edge midpoints off the knots), then push them 0.05 cells out:
    # well past the clamp box, so x +- eps stays clamped.
    xi = torch.clamp(xi + 0.0137, min=lo + 0.0137)
    xi = torch.minimum(xi, torch.tensor(hi, dtype=torch.float64) - 0.0113)
    ps.x = grid.to_world(xi)
    ps.v = torch.sign(xi - centre) * 0.05 * grid.dx / DT
    ps.C = ps.C * 0.1
    tensors, params = op_inputs("substep", ps, grid, order, clamp=True)
    params = params[:5] + ([0.0, 0.0], 0.0, 1e-9, [0, 0, 0, 0], [0, 0, 0, 0], True, 1)
    names = DIFF_INPUTS["substep"]

    def fn(*diff):
        return torch.ops.mpmtorch.substep(*diff, *params)

    inputs = tuple(tensors[k].detach().clone().requires_grad_(True) for k in names)
    assert torch.autograd.gradcheck(fn, inputs, **GRADCHECK_TOL["random"])


# ------------------------------------------------------------------------------------------------ opcheck


def _opcheck_cases():
    cases = []
    for order in ORDERS:
        for op in OPS:
            if op == "kirchhoff_stress" and order == 3:
                continue
            cases.append(pytest.param(op, order, id=f"{op}-{order}"))
    return cases


@pytest.mark.parametrize("op,order", _opcheck_cases())
def test_opcheck_forward_and_backward(op, order):
    ps = make_particles(n=6, grid=GRID_SMALL, order=order, seed=4)
    tensors, params = op_inputs(op, ps, GRID_SMALL, order)
    fwd_args = tuple(t.detach().clone().requires_grad_(k in DIFF_INPUTS[op]) for k, t in tensors.items())
    opcheck(getattr(torch.ops.mpmtorch, op).default, (*fwd_args, *params))
    fwd = forward_kwargs(op, (*tensors.values(), *params))
    cots = random_like(call(op, "ops", "compiled", tensors, params))
    opcheck(getattr(torch.ops.mpmtorch, f"{op}_backward").default, backward_args(op, fwd, cots))


# ------------------------------------------------------------------------------------------------ conservation


@pytest.mark.parametrize("backend", mpmtorch.BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
@pytest.mark.parametrize("order", ORDERS, ids=["quadratic", "cubic"])
@pytest.mark.parametrize("kind", ["random", "mixed"])
def test_p2g_conserves_mass_and_momentum(kind, order, dtype, backend):
    grid = GRID_ODD
    ps = make_particles(n=200, grid=grid, order=order, dtype=dtype, kind=kind, seed=8)
    dt = 2e-3
    gm, gp = mpmtorch.p2g(ps.x, ps.v, ps.C, ps.stress, ps.mass, ps.vol, grid.origin, grid.dx, grid.res, order, dt,
                          backend=backend)
    eps = torch.finfo(dtype).eps
    total_m = ps.mass.double().sum()
    assert abs(float(gm.double().sum() - total_m)) <= 64 * eps * float(total_m)
    # The affine term integrates to zero (first moment of the weights); its size sets the round-off scale.
    mv = (ps.mass[:, None] * ps.v).double()
    dinv = inertia_inv_scale(order) / grid.dx ** 2
    A = ps.mass[:, None, None] * ps.C - dt * dinv * ps.vol[:, None, None] * ps.stress
    scale = float(mv.abs().sum() + A.double().abs().sum() * grid.dx * width(order))
    err = (gp.double().sum(dim=(0, 1)) - mv.sum(0)).abs().max()
    assert float(err) <= 64 * eps * scale, f"momentum error {float(err):.3e} vs scale {scale:.3e}"
    gm2 = mpmtorch.p2g_mass(ps.x, ps.mass, grid.origin, grid.dx, grid.res, order, backend=backend)
    assert abs(float(gm2.double().sum() - total_m)) <= 64 * eps * float(total_m)
    # p2g_mass is the mass half of p2g.
    assert_close(gm2, gm, dtype, tol=8 * eps)


# ------------------------------------------------------------------------------------------------ G2P exactness


def _node_positions(grid: Grid, dtype) -> torch.Tensor:
    i = torch.arange(grid.res[0], dtype=torch.float64)
    j = torch.arange(grid.res[1], dtype=torch.float64)
    gi, gj = torch.meshgrid(i, j, indexing="ij")
    return torch.stack([grid.origin[0] + gi * grid.dx, grid.origin[1] + gj * grid.dx], dim=-1).to(dtype)


@pytest.mark.parametrize("backend", mpmtorch.BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
@pytest.mark.parametrize("order", ORDERS, ids=["quadratic", "cubic"])
def test_g2p_uniform_and_affine_fields_are_exact(order, dtype, backend):
    grid = GRID_ODD
    ps = make_particles(n=100, grid=grid, order=order, dtype=dtype, kind="mixed", seed=9)
    eps = torch.finfo(dtype).eps
    tol = 64 * eps
    u = torch.tensor([0.7, -1.3], dtype=dtype)
    grid_v = u.expand(*grid.res, 2).contiguous()
    v, C = mpmtorch.g2p(grid_v, ps.x, grid.origin, grid.dx, order, backend=backend)
    assert_close(v, u.expand_as(v), tol=tol, what="uniform v")
    dinv = inertia_inv_scale(order) / grid.dx ** 2
    c_scale = dinv * grid.dx * width(order) * float(u.abs().max())
    assert float(C.abs().max()) <= tol * c_scale, "uniform field must give C = 0"

    a = torch.tensor([0.4, -0.2], dtype=torch.float64)
    M = torch.tensor([[0.5, -1.5], [2.0, 0.25]], dtype=torch.float64)
    xn = _node_positions(grid, torch.float64)
    grid_v = (a + xn @ M.T).to(dtype).contiguous()
    v, C = mpmtorch.g2p(grid_v, ps.x, grid.origin, grid.dx, order, backend=backend)
    v_expected = (a + ps.x.double() @ M.T).to(dtype)
    v_scale = float(grid_v.abs().max())
    assert float((v - v_expected).abs().max()) <= tol * v_scale, "affine field: v != a + M x_p"
    c_scale = dinv * grid.dx * width(order) * v_scale
    assert float((C.double() - M).abs().max()) <= tol * c_scale, "affine field: C != M"


# ------------------------------------------------------------------------------------------------ weights


def _f_values(order: int) -> torch.Tensor:
    lo = 0.5 if order == 2 else 1.0
    f = torch.linspace(lo, lo + 1.0, 1001, dtype=torch.float64)[:-1]
    top = torch.nextafter(torch.tensor([lo + 1.0], dtype=torch.float64), torch.tensor([0.0], dtype=torch.float64))
    return torch.cat([f, top, torch.tensor([lo, lo + 0.5], dtype=torch.float64)])


@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
@pytest.mark.parametrize("order", ORDERS, ids=["quadratic", "cubic"])
def test_bspline_partition_of_unity_and_moments(order, dtype):
    f = _f_values(order).to(dtype)
    w = reference.bspline_weights(f, order)  # [F, W]
    assert w.shape == (f.shape[0], width(order))
    eps = torch.finfo(dtype).eps
    assert bool((w >= 0).all())
    assert float((w.sum(-1) - 1).abs().max()) <= 8 * eps
    k = torch.arange(width(order), dtype=dtype)
    d = k[None, :] - f[:, None]
    assert float((w * d).sum(-1).abs().max()) <= 16 * eps, "first moment sum w_k (k - f) must vanish"
    # Second moment: D = dx^2 / inertia_inv_scale, the reason D^-1 = 4/dx^2 (quadratic), 3/dx^2 (cubic).
    second = (w * d * d).sum(-1)
    assert float((second - 1.0 / inertia_inv_scale(order)).abs().max()) <= 32 * eps


# ------------------------------------------------------------------------------------------------ determinism


def _with_threads(n: int, fn):
    torch.set_num_threads(n)
    return fn()


@pytest.mark.parametrize("order", ORDERS, ids=["quadratic", "cubic"])
@pytest.mark.parametrize("op", ["p2g", "p2g_mass", "g2p", "substep"])
def test_cpu_results_bit_identical_across_thread_counts(op, order, restore_threads):
    grid = Grid(origin=(0.0, 0.0), dx=1.0 / 64, res=(64, 64))
    ps = make_particles(n=20000, grid=grid, order=order, dtype=torch.float32, seed=12)
    tensors, params = op_inputs(op, ps, grid, order)

    def run():
        return forward_backward(op, "ops", "compiled", tensors, params)

    out1, grad1 = _with_threads(1, run)
    out2, grad2 = _with_threads(2, run)
    assert torch.get_num_threads() == 2
    for i, (a, b) in enumerate(zip(out1, out2)):
        assert torch.equal(a, b), f"{op} output {i} differs between 1 and 2 threads"
    for name in DIFF_INPUTS[op]:
        assert torch.equal(grad1[name], grad2[name]), f"{op} grad_{name} differs between 1 and 2 threads"


# A forward + backward substep of n particles on two threads, in a fresh process (the threshold is read once per
# process), printed as a digest of its outputs and gradients.
SMALL_OP = r"""
import hashlib, sys, torch
import mpmtorch
sys.path.insert(0, "tests")
from conftest import Grid, make_particles
from test_ops import forward_backward, op_inputs
torch.set_num_threads(2)
grid = Grid(origin=(0.0, 0.0), dx=1.0 / 32, res=(32, 32))
ps = make_particles(n=int(sys.argv[1]), grid=grid, order=2, dtype=torch.float64, seed=5)
out, grad = forward_backward("substep", "ops", "compiled", *op_inputs("substep", ps, grid, 2))
h = hashlib.sha256()
for t in list(out) + [grad[k] for k in sorted(grad)]:
    h.update(t.detach().contiguous().numpy().tobytes())
print(h.hexdigest())
"""


@pytest.mark.parametrize("n", [300, 3000])
def test_the_thread_threshold_changes_no_bit(n):
    """Ops over fewer than kMinParticlesForThreads particles run on the calling thread; MPMTORCH_MIN_PARTICLES_FOR_THREADS
    moves the threshold (0: threads for every op, a huge count: none). Below, at and above it, the bits are the same."""
    import os
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    digests = {}
    for threshold in ("0", "100000000", "", "not a count"):
        env = dict(os.environ, MPMTORCH_MIN_PARTICLES_FOR_THREADS=threshold)
        run = subprocess.run([sys.executable, "-c", SMALL_OP, str(n)], env=env, capture_output=True, text=True,
                             timeout=300, cwd=root)
        assert run.returncode == 0, run.stderr[-3000:]
        digests[threshold] = run.stdout.split()[-1]
    assert len(set(digests.values())) == 1, digests


def _band_particles(grid: Grid, order: int, rows: tuple[float, float], n: int, seed: int, dtype=torch.float32):
    """``n`` random particles whose axis-0 grid coordinate lies in ``rows`` (clipped to the valid region)."""
    gen = torch.Generator().manual_seed(seed)
    xi = random_xi(n, grid, order, gen)
    lo, hi = grid.valid_range(order)
    a, b = max(rows[0], lo + 1e-3), min(rows[1], hi[0] - 1e-3)
    xi[:, 0] = a + (b - a) * torch.rand(n, generator=gen, dtype=torch.float64)
    return make_particles(x=grid.to_world(xi), grid=grid, order=order, dtype=dtype, seed=seed)


@pytest.mark.parametrize("order", ORDERS, ids=["quadratic", "cubic"])
@pytest.mark.parametrize("band", ["low_wall", "middle", "high_wall"])
def test_substep_on_a_band_of_rows(band, order, restore_threads):
    """The CPU substep zeroes and updates only the grid rows the stencils touch, in scratch grids kept between calls:
    after a call that filled the whole grid, a scene in a band of rows (at a wall or inside) must still match the
    reference and be bit-identical for 1 and 2 threads."""
    grid = Grid(origin=(0.0, 0.0), dx=1.0 / 64, res=(64, 64))
    rows = {"low_wall": (0.0, 4.0), "middle": (30.0, 33.5), "high_wall": (59.0, 64.0)}[band]
    full = make_particles(n=4000, grid=grid, order=order, dtype=torch.float32, seed=21)
    # Enough particles that the op runs on both threads (fewer run on one: csrc/cpu/parallel_cpu.h).
    ps = _band_particles(grid, order, rows, min_particles_for_threads() + 200, seed=22)
    results = {}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        forward_backward("substep", "ops", "compiled", *op_inputs("substep", full, grid, order))  # fill the scratch
        results[threads] = forward_backward("substep", "ops", "compiled", *op_inputs("substep", ps, grid, order))
    out_r, grad_r = forward_backward("substep", "ops", "reference", *op_inputs("substep", ps, grid, order))
    (out1, grad1), (out2, grad2) = results[1], results[2]
    for i, (a, b, r) in enumerate(zip(out1, out2, out_r)):
        assert torch.equal(a, b), f"substep output {i} differs between 1 and 2 threads"
        assert_close(a, r, torch.float32, what=f"substep output {i}")
    for name in DIFF_INPUTS["substep"]:
        assert torch.equal(grad1[name], grad2[name]), f"substep grad_{name} differs between 1 and 2 threads"
        assert_close(grad1[name], grad_r[name], torch.float32, what=f"substep grad_{name}")


# ------------------------------------------------------------------------------------------------ materials

MATERIALS = {"fixed_corotated": 0, "neo_hookean": 1, "fluid": 2}


def _material_inputs(F, material_id, mu=2.0, lam=3.0):
    n = F.shape[0]
    return (F.contiguous(), torch.full((n,), mu, dtype=F.dtype), torch.full((n,), lam, dtype=F.dtype),
            torch.full((n,), material_id, dtype=torch.int32))


def _rotations(n: int, dtype) -> torch.Tensor:
    theta = torch.linspace(-math.pi, math.pi, n, dtype=torch.float64)
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2).to(dtype)


@pytest.mark.parametrize("backend", mpmtorch.BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
@pytest.mark.parametrize("material", list(MATERIALS))
def test_stress_zero_at_rest(material, dtype, backend):
    F = torch.eye(2, dtype=dtype).expand(5, 2, 2)
    tau = mpmtorch.kirchhoff_stress(*_material_inputs(F, MATERIALS[material]), backend=backend)
    assert torch.equal(tau, torch.zeros_like(tau))


@pytest.mark.parametrize("backend", mpmtorch.BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
@pytest.mark.parametrize("material", ["fixed_corotated", "neo_hookean"])
def test_stress_zero_under_rotation(material, dtype, backend):
    F = _rotations(33, dtype)
    tau = mpmtorch.kirchhoff_stress(*_material_inputs(F, MATERIALS[material]), backend=backend)
    assert float(tau.abs().max()) <= 16 * torch.finfo(dtype).eps * 3.0


@pytest.mark.parametrize("backend", mpmtorch.BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
def test_fixed_corotated_inverted_is_finite(dtype, backend):
    gen = torch.Generator().manual_seed(3)
    F = torch.randn(64, 2, 2, generator=gen, dtype=torch.float64)
    F[:, 0, :] = torch.where(torch.linalg.det(F)[:, None] > 0, -F[:, 0, :], F[:, 0, :])  # det F < 0 everywhere
    assert bool((torch.linalg.det(F) < 0).all())
    F = F.to(dtype).requires_grad_(True)
    _, mu, lam, mat = _material_inputs(F.detach(), 0)
    tau = mpmtorch.kirchhoff_stress(F, mu, lam, mat, backend=backend)
    (gF,) = torch.autograd.grad(tau, F, torch.ones_like(tau))
    assert bool(torch.isfinite(tau).all()) and bool(torch.isfinite(gF).all())


def _singular_F(dtype) -> torch.Tensor:
    """F = [[a, b], [b, -a]]: a reflection times a scale, where the closest rotation is undefined."""
    ab = torch.tensor([[0.3, 0.4], [1.0, 0.0], [0.0, 2.0], [-0.5, 0.7], [0.0, 0.0]], dtype=torch.float64)
    a, b = ab[:, 0], ab[:, 1]
    return torch.stack([torch.stack([a, b], -1), torch.stack([b, -a], -1)], -2).to(dtype)


@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
@pytest.mark.parametrize("material", ["fixed_corotated", "fluid"])
def test_singular_rotation_configuration_is_finite(material, dtype):
    F = _singular_F(dtype).requires_grad_(True)
    _, mu, lam, mat = _material_inputs(F.detach(), MATERIALS[material])
    mu.requires_grad_(True)
    lam.requires_grad_(True)
    tau = mpmtorch.kirchhoff_stress(F, mu, lam, mat)
    grads = torch.autograd.grad(tau, (F, mu, lam), torch.ones_like(tau))
    assert bool(torch.isfinite(tau).all())
    assert all(bool(torch.isfinite(g).all()) for g in grads)
    # Forward and gradient agree with the reference (both choose R = I there and hold it constant).
    F_r, mu_r, lam_r = (t.detach().clone().requires_grad_(True) for t in (F, mu, lam))
    tau_ref = mpmtorch.kirchhoff_stress(F_r, mu_r, lam_r, mat, backend="reference")
    grads_ref = torch.autograd.grad(tau_ref, (F_r, mu_r, lam_r), torch.ones_like(tau_ref))
    assert_close(tau.detach(), tau_ref.detach(), dtype)
    for name, g, g_ref in zip(("F", "mu", "lam"), grads, grads_ref):
        assert bool(torch.isfinite(g_ref).all()), f"reference grad_{name} at the singular configuration: {g_ref}"
        assert_close(g, g_ref, dtype, what=f"grad_{name} at the singular configuration")


@pytest.mark.parametrize("entry", ENTRIES)
@pytest.mark.parametrize("backend", mpmtorch.BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
@pytest.mark.parametrize("J_bad", [-0.5, 0.0])
def test_neo_hookean_nonpositive_J_raises_naming_particle(J_bad, dtype, backend, entry):
    F = torch.eye(2, dtype=dtype).repeat(6, 1, 1)
    F[3, 1, 1] = J_bad  # det F = J_bad at particle 3
    F[5, 0, 0] = -1.0  # a later bad particle: the first one is named
    args = _material_inputs(F, MATERIALS["neo_hookean"])
    with pytest.raises(ValueError, match=r"kirchhoff_stress: neo-Hookean .*particle 3 has J"):
        if entry == "public":
            mpmtorch.kirchhoff_stress(*args, backend=backend)
        elif backend == "compiled":
            torch.ops.mpmtorch.kirchhoff_stress(*args)
        else:
            reference.kirchhoff_stress(*args)


# ------------------------------------------------------------------------------------------------ empty input


def _empty_case(op, dtype):
    ps = make_particles(torch.empty(0, 2, dtype=torch.float64), grid=GRID_SMALL, dtype=dtype)
    return op_inputs(op, ps, GRID_SMALL, 2)


@pytest.mark.parametrize("entry", ENTRIES)
@pytest.mark.parametrize("backend", mpmtorch.BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
@pytest.mark.parametrize("op", OPS)
def test_empty_input(op, dtype, backend, entry):
    tensors, params = _empty_case(op, dtype)
    out, grads = forward_backward(op, entry, backend, tensors, params)
    res = list(GRID_SMALL.res)
    expected_shapes = {
        "p2g": [res, res + [2]],
        "g2p": [[0, 2], [0, 2, 2]],
        "p2g_mass": [res],
        "kirchhoff_stress": [[0, 2, 2]],
        "substep": [[0, 2], [0, 2], [0, 2, 2], [0, 2, 2]],
        "substep_elastic": [[0, 2], [0, 2], [0, 2, 2], [0, 2, 2]],
    }[op]
    assert [list(o.shape) for o in out] == expected_shapes
    for o in out:
        assert o.dtype == dtype
        assert torch.equal(o, torch.zeros_like(o)), f"{op}: empty input must give zero / empty outputs"
    for name, g in grads.items():
        assert g.shape == tensors[name].shape
        assert torch.equal(g, torch.zeros_like(g)), f"{op}: grad_{name} of empty input must be zero"


@pytest.mark.parametrize("backend", mpmtorch.BACKENDS)
@pytest.mark.parametrize("op", OPS)
def test_empty_input_keeps_graph(op, backend):
    """loss.backward() through an op with N = 0 gives zero gradients, not 'does not require grad'."""
    tensors, params = _empty_case(op, torch.float64)
    leaves = {k: (t.clone().requires_grad_(True) if k in DIFF_INPUTS[op] else t) for k, t in tensors.items()}
    out = call(op, "public", backend, leaves, params)
    assert all(o.requires_grad for o in out)


@pytest.mark.parametrize("op", OPS)
def test_empty_input_backward_ops(op):
    tensors, params = _empty_case(op, torch.float64)
    fwd = forward_kwargs(op, (*tensors.values(), *params))
    grads = getattr(torch.ops.mpmtorch, f"{op}_backward")(*backward_args(op, fwd))
    grads = grads if isinstance(grads, tuple) else (grads,)
    for g, name in zip(grads, DIFF_INPUTS[op]):
        assert g.shape == tensors[name].shape and torch.equal(g, torch.zeros_like(g))


# ------------------------------------------------------------------------------------------------ meta / fake


@pytest.mark.parametrize("op", OPS)
def test_meta_tensors_run_the_fake_kernels(op):
    ps = make_particles(n=5, grid=GRID_SMALL, seed=1)
    tensors, params = op_inputs(op, ps, GRID_SMALL, 2)
    real = call(op, "public", "compiled", tensors, params)
    meta = call(op, "public", "compiled", {k: t.to("meta") for k, t in tensors.items()}, params)
    assert [o.shape for o in meta] == [o.shape for o in real]
    assert all(o.device.type == "meta" and o.dtype == r.dtype for o, r in zip(meta, real))
