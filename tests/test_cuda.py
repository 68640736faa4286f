"""The CUDA kernels against the CPU kernels, op by op, forward and backward, plus gradcheck and a whole rollout.

The CPU kernels are the oracle here: they are deterministic and are themselves tested against the pure-torch twins
(mpmtorch.ops.reference). GPU scatters use float atomics, so their results are not bit-reproducible: float64 is compared
with a tight relative tolerance (1e-10 of the largest magnitude), float32 by relative L2 error.

The CUDA cases run wherever torch sees a CUDA device and mpmtorch._C was built with its CUDA kernels
(MPMTORCH_CUDA=1, see scripts/gpu_check.sh), and skip with the reason elsewhere; every test also runs with the CPU
kernels as the device under test, so the call sequences stay current with the op schemas on any machine.
gradcheck on CUDA passes nondet_tol: the scatters' float64 atomics reorder sums between the repeated evaluations.

Shapes: x [N, 2], v [N, 2], C / F / stress [N, 2, 2], mass / vol [N]; grids [*res] and [*res, 2].
"""

from __future__ import annotations

import pytest
import torch

import mpmtorch  # noqa: F401  (loads mpmtorch._C, which registers the ops)
from mpmtorch.ops import errors


def _skip_reason() -> str | None:
    if not torch.cuda.is_available():
        return "no CUDA device (torch.cuda.is_available() is False)"
    if not torch._C._dispatch_has_kernel_for_dispatch_key("mpmtorch::p2g", "CUDA"):
        return "mpmtorch._C was built without its CUDA kernels (rebuild with MPMTORCH_CUDA=1 and nvcc on PATH)"
    return None


_REASON = _skip_reason()

# The device under test. "cpu" runs every call of this file against the CPU kernels (CPU compared with CPU): on a
# machine without a GPU it still checks that each call matches the op schemas and that the errors expected here
# are the ones the ops raise, so this file cannot drift from the ops unnoticed.
DEVICES = [pytest.param("cuda", marks=pytest.mark.skipif(_REASON is not None, reason=_REASON or "")), "cpu"]


@pytest.fixture(params=DEVICES)
def dev(request):
    return request.param


def _sync(dev) -> None:
    if dev == "cuda":
        torch.cuda.synchronize()


ops = torch.ops.mpmtorch

DTYPES = (torch.float64, torch.float32)
ORDERS = (2, 3)
ORIGIN = [0.3, -0.2]
DX = 0.1
RES = [16, 20]  # not square, so a swapped axis shows
DT = 2e-3
GRAVITY = [0.0, -9.8]
WALL_KIND = [1, 2, 0, 1]  # axis 0: slip low, sticky high; axis 1: none low, slip high
WALL_BAND = [2, 2, 0, 3]
REL64 = 1e-10
# float32: the CPU kernels' own float32 error against float64 is <= 2e-6 (relative L2) on these scenes, so two
# float32 results that differ only in summation order agree well within this; a wrong term shows as >= 1e-3.
REL_L2_32 = 2e-5


# --------------------------------------------------------------------------------------------------- helpers


def _close(actual: torch.Tensor, expected: torch.Tensor, what: str, rel_l2_32: float = REL_L2_32) -> None:
    """float64: elementwise within REL64 of the largest |expected|; float32: relative L2 error below rel_l2_32."""
    actual = actual.detach().cpu()
    expected = expected.detach().cpu()
    assert actual.shape == expected.shape, f"{what}: shape {list(actual.shape)} != {list(expected.shape)}"
    assert torch.isfinite(actual).all(), f"{what}: non-finite values on CUDA"
    scale = float(expected.abs().max()) if expected.numel() else 0.0
    if scale == 0.0:
        assert float(actual.abs().max() if actual.numel() else 0.0) == 0.0, f"{what}: expected all zeros"
        return
    if expected.dtype == torch.float64:
        err = float((actual - expected).abs().max())
        assert err <= REL64 * scale, f"{what}: max |cuda - cpu| = {err:.3e} > {REL64:g} * {scale:.3e}"
    else:
        rel = float(torch.linalg.vector_norm(actual.double() - expected.double()) /
                    torch.linalg.vector_norm(expected.double()))
        assert rel <= rel_l2_32, f"{what}: relative L2 error {rel:.3e} > {rel_l2_32:g}"


def _close_all(actual, expected, names) -> None:
    for a, e, name in zip(actual, expected, names):
        _close(a, e, name)


def _positions(n: int, order: int, gen: torch.Generator, dtype) -> torch.Tensor:
    """[n, 2] positions inside the region where every stencil fits the grid, about half of them in tight clusters
    (many particles per cell and runs of equal keys longer than a warp, which is what the warp aggregation sees)."""
    lo_m, hi_m = (0.5, 1.5) if order == 2 else (1.0, 2.0)
    lo = torch.tensor([lo_m + 0.05, lo_m + 0.05], dtype=torch.float64)
    hi = torch.tensor([r - hi_m - 0.05 for r in RES], dtype=torch.float64)
    n_spread = n // 2
    xi = lo + (hi - lo) * torch.rand(n_spread, 2, generator=gen, dtype=torch.float64)
    centers = lo + 1.0 + (hi - lo - 2.0) * torch.rand(4, 2, generator=gen, dtype=torch.float64)
    which = torch.randint(0, 4, (n - n_spread,), generator=gen)
    jitter = 0.3 * (torch.rand(n - n_spread, 2, generator=gen, dtype=torch.float64) - 0.5)
    xi = torch.cat([xi, centers[which] + jitter])
    xi = xi[torch.randperm(n, generator=gen)]
    return (torch.tensor(ORIGIN, dtype=torch.float64) + DX * xi).to(dtype)


def _particles(n: int, order: int, dtype, seed: int = 0) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    eye = torch.eye(2, dtype=torch.float64)

    def r(*shape, scale=1.0):
        return (scale * torch.randn(*shape, generator=gen, dtype=torch.float64)).to(dtype)

    F = (eye + 0.1 * torch.randn(n, 2, 2, generator=gen, dtype=torch.float64)).to(dtype)
    return {
        "x": _positions(n, order, gen, dtype),
        "v": r(n, 2),
        "C": r(n, 2, 2, scale=2.0),
        "F": F,
        "stress": r(n, 2, 2, scale=50.0),
        "mass": (0.5 + torch.rand(n, generator=gen, dtype=torch.float64)).to(dtype),
        "vol": (0.5 + torch.rand(n, generator=gen, dtype=torch.float64)).to(dtype) * DX * DX / 4,
    }


def _to(d: dict, device) -> dict:
    return {k: t.to(device) for k, t in d.items()}


def _grid_args(order):
    return ORIGIN, DX, RES, order


def _substep_args(order, clamp):
    return (ORIGIN, DX, RES, order, DT, GRAVITY, 0.5, 1e-12, WALL_KIND, WALL_BAND, clamp)


def _randn_like(t: torch.Tensor, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(t.shape, generator=gen, dtype=torch.float64).to(t.dtype)


# --------------------------------------------------------------------------------------------------- forward/backward


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("order", ORDERS)
def test_p2g_and_backward(dtype, order, dev):
    p = _particles(700, order, dtype)
    args = _grid_args(order) + (DT,)
    cpu = ops.p2g(p["x"], p["v"], p["C"], p["stress"], p["mass"], p["vol"], *args)
    q = _to(p, dev)
    gpu = ops.p2g(q["x"], q["v"], q["C"], q["stress"], q["mass"], q["vol"], *args)
    _close_all(gpu, cpu, ["grid_mass", "grid_momentum"])

    ggm, ggp = _randn_like(cpu[0], 1), _randn_like(cpu[1], 2)
    cpu_b = ops.p2g_backward(ggm, ggp, p["x"], p["v"], p["C"], p["stress"], p["mass"], p["vol"], *args)
    gpu_b = ops.p2g_backward(ggm.to(dev), ggp.to(dev), q["x"], q["v"], q["C"], q["stress"], q["mass"], q["vol"], *args)
    _close_all(gpu_b, cpu_b, ["grad_x", "grad_v", "grad_C", "grad_stress", "grad_mass", "grad_vol"])


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("order", ORDERS)
def test_g2p_and_backward(dtype, order, dev):
    p = _particles(700, order, dtype)
    grid_v = _randn_like(torch.empty(RES + [2], dtype=dtype), 3)
    cpu = ops.g2p(grid_v, p["x"], ORIGIN, DX, order)
    gpu = ops.g2p(grid_v.to(dev), p["x"].to(dev), ORIGIN, DX, order)
    _close_all(gpu, cpu, ["v", "C"])

    gv, gC = _randn_like(cpu[0], 4), _randn_like(cpu[1], 5)
    cpu_b = ops.g2p_backward(gv, gC, grid_v, p["x"], ORIGIN, DX, order)
    gpu_b = ops.g2p_backward(gv.to(dev), gC.to(dev), grid_v.to(dev), p["x"].to(dev), ORIGIN, DX, order)
    _close_all(gpu_b, cpu_b, ["grad_grid_v", "grad_x"])


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("order", ORDERS)
def test_p2g_mass_and_backward(dtype, order, dev):
    p = _particles(700, order, dtype)
    cpu = ops.p2g_mass(p["x"], p["mass"], *_grid_args(order))
    gpu = ops.p2g_mass(p["x"].to(dev), p["mass"].to(dev), *_grid_args(order))
    _close(gpu, cpu, "grid_mass")

    ggm = _randn_like(cpu, 6)
    cpu_b = ops.p2g_mass_backward(ggm, p["x"], p["mass"], *_grid_args(order))
    gpu_b = ops.p2g_mass_backward(ggm.to(dev), p["x"].to(dev), p["mass"].to(dev), *_grid_args(order))
    _close_all(gpu_b, cpu_b, ["grad_x", "grad_mass"])


def _materials(n: int, dtype, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    F = (torch.eye(2, dtype=torch.float64) + 0.3 * torch.randn(n, 2, 2, generator=gen, dtype=torch.float64))
    F[F.det() <= 0.05] = torch.eye(2, dtype=torch.float64)  # neo-Hookean needs J > 0
    mu = 10.0 + 90.0 * torch.rand(n, generator=gen, dtype=torch.float64)
    lam = 10.0 + 90.0 * torch.rand(n, generator=gen, dtype=torch.float64)
    material = torch.arange(n, dtype=torch.int32) % 3
    return F.to(dtype), mu.to(dtype), lam.to(dtype), material


@pytest.mark.parametrize("dtype", DTYPES)
def test_kirchhoff_stress_and_backward(dtype, dev):
    F, mu, lam, material = _materials(300, dtype)
    cpu = ops.kirchhoff_stress(F, mu, lam, material)
    gpu = ops.kirchhoff_stress(F.to(dev), mu.to(dev), lam.to(dev), material.to(dev))
    _close(gpu, cpu, "tau")

    G = _randn_like(cpu, 7)
    cpu_b = ops.kirchhoff_stress_backward(G, F, mu, lam, material)
    gpu_b = ops.kirchhoff_stress_backward(G.to(dev), F.to(dev), mu.to(dev), lam.to(dev), material.to(dev))
    _close_all(gpu_b, cpu_b, ["grad_F", "grad_mu", "grad_lam"])


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("clamp", (False, True))
def test_substep_and_backward(dtype, order, clamp, dev):
    p = _particles(700, order, dtype)
    if clamp:  # a few particles at the low y edge, which has no wall, moving out: the clamp is active for them
        lo_m = 0.5 if order == 2 else 1.0
        p["x"][:20, 1] = ORIGIN[1] + DX * (lo_m + 0.1)
        p["v"][:20] = torch.tensor([0.0, -300.0], dtype=dtype)
    names = ("x", "v", "C", "F", "stress", "mass", "vol")
    args = _substep_args(order, clamp)
    cpu = ops.substep(*(p[k] for k in names), *args)
    q = _to(p, dev)
    gpu = ops.substep(*(q[k] for k in names), *args)
    _close_all(gpu, cpu, ["x_new", "v_new", "C_new", "F_new"])

    grads = [_randn_like(t, 10 + i) for i, t in enumerate(cpu)]
    # The backward takes the forward's v' and C' after the cotangents (the schema of csrc/ops.cpp).
    cpu_b = ops.substep_backward(*grads, cpu[1], cpu[2], *(p[k] for k in names), *args)
    gpu_b = ops.substep_backward(*(g.to(dev) for g in grads), gpu[1], gpu[2], *(q[k] for k in names), *args)
    _close_all(gpu_b, cpu_b, ["grad_x", "grad_v", "grad_C", "grad_F", "grad_stress", "grad_mass", "grad_vol"])


@pytest.mark.parametrize("dtype", DTYPES)
def test_all_particles_in_one_cell(dtype, dev):
    """Every lane of every warp shares one key: the longest segments, spanning many warps."""
    n = 1000
    gen = torch.Generator().manual_seed(3)
    x = torch.tensor(ORIGIN, dtype=torch.float64) + DX * (7.2 + 0.5 * torch.rand(n, 2, generator=gen,
                                                                                 dtype=torch.float64))
    p = _particles(n, 2, dtype)
    p["x"] = x.to(dtype)
    args = _grid_args(2) + (DT,)
    cpu = ops.p2g(p["x"], p["v"], p["C"], p["stress"], p["mass"], p["vol"], *args)
    q = _to(p, dev)
    gpu = ops.p2g(q["x"], q["v"], q["C"], q["stress"], q["mass"], q["vol"], *args)
    _close_all(gpu, cpu, ["grid_mass", "grid_momentum"])


# --------------------------------------------------------------------------------------------------- launch hygiene


def test_empty_input_returns_zeros(dev):
    p = _to(_particles(0, 2, torch.float64), dev)
    grid_mass, grid_mom = ops.p2g(p["x"], p["v"], p["C"], p["stress"], p["mass"], p["vol"], *_grid_args(2), DT)
    assert grid_mass.shape == tuple(RES) and grid_mom.shape == tuple(RES + [2])
    assert grid_mass.device.type == dev and float(grid_mass.abs().sum()) == 0.0 and float(grid_mom.abs().sum()) == 0.0
    out = ops.substep(*(p[k] for k in ("x", "v", "C", "F", "stress", "mass", "vol")), *_substep_args(2, False))
    assert all(t.shape[0] == 0 and t.device.type == dev for t in out)


@pytest.mark.parametrize("order", ORDERS)
def test_out_of_grid_particle_is_an_error_naming_it(order, dev):
    p = _particles(300, order, torch.float64)
    p["x"][137] = torch.tensor([ORIGIN[0] + 0.2 * DX, ORIGIN[1] + 5 * DX], dtype=torch.float64)  # below the margin
    p["x"][200] = torch.tensor([ORIGIN[0] + 100 * DX, ORIGIN[1]], dtype=torch.float64)
    q = _to(p, dev)
    names = ("x", "v", "C", "F", "stress", "mass", "vol")
    calls = {
        "p2g": lambda: ops.p2g(q["x"], q["v"], q["C"], q["stress"], q["mass"], q["vol"], *_grid_args(order), DT),
        "p2g_mass": lambda: ops.p2g_mass(q["x"], q["mass"], *_grid_args(order)),
        "g2p": lambda: ops.g2p(torch.zeros(RES + [2], dtype=torch.float64, device=dev), q["x"], ORIGIN, DX, order),
        "substep": lambda: ops.substep(*(q[k] for k in names), *_substep_args(order, True)),
        "substep_backward": lambda: ops.substep_backward(q["x"], q["v"], q["C"], q["F"], q["v"], q["C"],
                                                         *(q[k] for k in names), *_substep_args(order, True)),
    }
    for name, call in calls.items():
        with pytest.raises(ValueError, match=rf"mpmtorch\.{name}: particle 137 .*outside the grid"):
            call()
    _sync(dev)  # no asynchronous fault was left behind


def test_non_finite_position_is_an_error(dev):
    p = _particles(100, 2, torch.float64)
    p["x"][42, 1] = float("nan")
    q = _to(p, dev)
    with pytest.raises(ValueError, match=r"particle 42 has a non-finite position"):
        ops.p2g(q["x"], q["v"], q["C"], q["stress"], q["mass"], q["vol"], *_grid_args(2), DT)


@pytest.mark.parametrize("order", ORDERS)
def test_public_functions_raise_typed_errors(order, dev):
    """The device's status readback becomes the same typed exceptions as on the CPU (op, argument, index)."""
    p = _particles(300, order, torch.float64)
    p["x"][137] = torch.tensor([ORIGIN[0] + 0.2 * DX, ORIGIN[1] + 5 * DX], dtype=torch.float64)
    q = _to(p, dev)
    with pytest.raises(errors.OutOfGridError) as info:
        mpmtorch.substep(*(q[k] for k in ("x", "v", "C", "F", "stress", "mass", "vol")), *_substep_args(order, True))
    assert (info.value.op, info.value.argument, info.value.index) == ("mpmtorch.substep", "x", 137)
    q["x"][137, 0] = float("nan")
    with pytest.raises(errors.NonFiniteInputError) as info:
        mpmtorch.p2g_mass(q["x"], q["mass"], *_grid_args(order))
    assert (info.value.argument, info.value.index) == ("x", 137)


def test_neo_hookean_with_inverted_F_is_an_error(dev):
    F, mu, lam, material = _materials(50, torch.float64)
    material[:] = 1
    F[17] = torch.tensor([[1.0, 0.0], [0.0, -1.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match=r"kirchhoff_stress: neo-Hookean .* particle 17 has J = -1"):
        ops.kirchhoff_stress(F.to(dev), mu.to(dev), lam.to(dev), material.to(dev))


def test_mixed_devices_are_an_error(dev):
    p = _particles(10, 2, torch.float64)
    other = "cpu" if dev == "cuda" else "meta"
    with pytest.raises(ValueError, match=r"mpmtorch\.p2g: v must be on"):
        ops.p2g(p["x"].to(dev), p["v"].to(other), p["C"].to(dev), p["stress"].to(dev), p["mass"].to(dev),
                p["vol"].to(dev), *_grid_args(2), DT)


def test_runs_on_current_device_and_stream(dev):
    if dev != "cuda":
        pytest.skip("streams are CUDA's")
    p = _to(_particles(200, 2, torch.float64), "cuda")
    stream = torch.cuda.Stream()
    with torch.cuda.stream(stream):
        out = ops.p2g(p["x"], p["v"], p["C"], p["stress"], p["mass"], p["vol"], *_grid_args(2), DT)
    stream.synchronize()
    ref = ops.p2g(*(p[k].cpu() for k in ("x", "v", "C", "stress", "mass", "vol")), *_grid_args(2), DT)
    _close_all(out, ref, ["grid_mass", "grid_momentum"])


# --------------------------------------------------------------------------------------------------- gradcheck


def _leaf(t, dev):
    return t.detach().to(dev).requires_grad_(True)


def _gradcheck(fn, inputs, dev):
    # CUDA scatters add with atomics: repeated evaluations differ in the last bits (nondet_tol), float64 still.
    return torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, nondet_tol=1e-12 if dev == "cuda" else 0.0)


@pytest.mark.parametrize("order", ORDERS)
def test_gradcheck_p2g(order, dev):
    p = _particles(12, order, torch.float64, seed=5)
    inputs = [_leaf(p[k], dev) for k in ("x", "v", "C", "stress", "mass", "vol")]
    assert _gradcheck(lambda *a: ops.p2g(*a, *_grid_args(order), DT), inputs, dev)


@pytest.mark.parametrize("order", ORDERS)
def test_gradcheck_g2p(order, dev):
    p = _particles(12, order, torch.float64, seed=6)
    grid_v = _leaf(_randn_like(torch.empty(RES + [2], dtype=torch.float64), 8), dev)
    assert _gradcheck(lambda g, x: ops.g2p(g, x, ORIGIN, DX, order), [grid_v, _leaf(p["x"], dev)], dev)


@pytest.mark.parametrize("order", ORDERS)
def test_gradcheck_p2g_mass(order, dev):
    p = _particles(12, order, torch.float64, seed=7)
    assert _gradcheck(lambda x, m: ops.p2g_mass(x, m, *_grid_args(order)),
                      [_leaf(p["x"], dev), _leaf(p["mass"], dev)], dev)


def test_gradcheck_kirchhoff_stress(dev):
    F, mu, lam, material = _materials(12, torch.float64, seed=8)
    material = material.to(dev)
    assert _gradcheck(lambda F_, mu_, lam_: ops.kirchhoff_stress(F_, mu_, lam_, material),
                      [_leaf(F, dev), _leaf(mu, dev), _leaf(lam, dev)], dev)


@pytest.mark.parametrize("order", ORDERS)
def test_gradcheck_substep(order, dev):
    p = _particles(12, order, torch.float64, seed=9)
    inputs = [_leaf(p[k], dev) for k in ("x", "v", "C", "F", "stress", "mass", "vol")]
    args = _substep_args(order, False)
    assert _gradcheck(lambda *a: ops.substep(*a, *args), inputs, dev)


@pytest.mark.parametrize("order", ORDERS)
def test_gradcheck_substep_clamped(order, dev):
    """With the clamp active for some particles (their dL/dx' component is cut)."""
    p = _particles(10, order, torch.float64, seed=11)
    lo_m = 0.5 if order == 2 else 1.0
    p["x"][:3, 1] = ORIGIN[1] + DX * (lo_m + 0.1)
    p["v"][:3] = torch.tensor([0.0, -300.0], dtype=torch.float64)
    inputs = [_leaf(p[k], dev) for k in ("x", "v", "C", "F", "stress", "mass", "vol")]
    args = _substep_args(order, True)
    assert _gradcheck(lambda *a: ops.substep(*a, *args), inputs, dev)


# --------------------------------------------------------------------------------------------------- rollout


def _rollout(p: dict, material: torch.Tensor, mu: torch.Tensor, lam: torch.Tensor, steps: int, order: int):
    """Chains the substep op with fixed-corotated stress from the stress op: returns the final (x, v, C, F)."""
    x, v, C, F = p["x"], p["v"], p["C"], p["F"]
    args = _substep_args(order, True)
    for _ in range(steps):
        stress = ops.kirchhoff_stress(F, mu, lam, material)
        x, v, C, F = ops.substep(x, v, C, F, stress, p["mass"], p["vol"], *args)
    return x, v, C, F


@pytest.mark.parametrize("dtype", DTYPES)
def test_rollout_matches_cpu_forward_and_gradient(dtype, dev):
    steps, order, n = 25, 2, 400
    p = _particles(n, order, dtype, seed=12)
    p["C"] = torch.zeros_like(p["C"])
    p["v"] = 0.5 * p["v"]
    material = torch.zeros(n, dtype=torch.int32)
    mu0 = torch.full((n,), 40.0, dtype=dtype)
    lam0 = torch.full((n,), 60.0, dtype=dtype)
    weights = _randn_like(p["x"], 13)

    results = {}
    for device in ("cpu", dev):
        q = _to(p, device)
        v0 = q["v"].clone().requires_grad_(True)
        mu = mu0.to(device).requires_grad_(True)
        q["v"] = v0
        x, v, C, F = _rollout(q, material.to(device), mu, lam0.to(device), steps, order)
        loss = (x * weights.to(device)).sum() + 0.1 * (F * F).sum()
        grad_v0, grad_mu = torch.autograd.grad(loss, [v0, mu])
        results[device] = (x, v, C, F, grad_v0, grad_mu)
    names = ["x_T", "v_T", "C_T", "F_T", "dL/dv_0", "dL/dmu"]
    for a, e, name in zip(results[dev], results["cpu"], names):
        # float32 error grows over the steps; 1e-4 relative L2 after 25 steps still separates a wrong kernel
        # (errors of order 1) from atomic-order noise (~1e-7 per step).
        _close(a, e, name, rel_l2_32=1e-4)
