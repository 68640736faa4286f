"""The op boundary written once (issue #10): dimensions from the inputs, typed errors from kernel statuses, the
checked grid size, argument validation in the registered ops themselves, the substep parameter struct, and 3D
agreement of the D-generic ops with their twins.

Shapes: x [N, D], v [N, D], C / F / stress [N, D, D], mass / vol [N]; D = 3 here unless named otherwise.
"""

from __future__ import annotations

import math
import pathlib
import re

import pytest
import torch

import mpmtorch
from mpmtorch.ops import errors, reference
from mpmtorch.ops.params import MAX_GRID_NODES, SubstepParams
from mpmtorch.physics.stability import NonFiniteError, OutOfDomainError, SimulationError

from conftest import GRID_SMALL, make_particles

pytestmark = pytest.mark.usefixtures("one_thread")

ROOT = pathlib.Path(__file__).resolve().parents[1]
f64 = torch.float64

# A 3D grid with a non-dyadic dx and three different resolutions, so a swapped axis shows.
ORIGIN3 = [-0.3, 0.1, 0.25]
DX3 = 0.07
RES3 = [9, 8, 7]
DT = 1e-3
WALLS3 = dict(gravity=[0.3, -9.8, 1.1], drag=0.5, mass_threshold=1e-9, wall_kind=[2, 1, 1, 1, 0, 2],
              wall_band=[2, 2, 2, 1, 0, 2])


def particles3(n: int, order: int, seed: int = 0) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    lo, hi = (0.5, 1.5) if order == 2 else (1.0, 2.0)
    span = torch.tensor([r - hi - lo - 0.02 for r in RES3], dtype=f64)
    xi = lo + 0.01 + span * torch.rand(n, 3, generator=gen, dtype=f64)
    eye = torch.eye(3, dtype=f64)
    return dict(
        x=(torch.tensor(ORIGIN3, dtype=f64) + DX3 * xi).contiguous(),
        v=torch.randn(n, 3, generator=gen, dtype=f64),
        C=3.0 * torch.randn(n, 3, 3, generator=gen, dtype=f64),
        F=(eye + 0.2 * torch.randn(n, 3, 3, generator=gen, dtype=f64)).contiguous(),
        stress=10.0 * torch.randn(n, 3, 3, generator=gen, dtype=f64),
        mass=0.5 + torch.rand(n, generator=gen, dtype=f64),
        vol=(0.5 + torch.rand(n, generator=gen, dtype=f64)) * DX3 ** 3,
    )


def inputs3(op: str, p: dict, order: int):
    """(tensors by schema name, the non-tensor schema tail) of a 3D call of `op`."""
    if op == "p2g":
        return {k: p[k] for k in ("x", "v", "C", "stress", "mass", "vol")}, (ORIGIN3, DX3, RES3, order, DT)
    if op == "g2p":
        gen = torch.Generator().manual_seed(5)
        return dict(grid_v=torch.randn(*RES3, 3, generator=gen, dtype=f64), x=p["x"]), (ORIGIN3, DX3, order)
    if op == "p2g_mass":
        return dict(x=p["x"], mass=p["mass"]), (ORIGIN3, DX3, RES3, order)
    if op == "substep":
        w = WALLS3
        return ({k: p[k] for k in ("x", "v", "C", "F", "stress", "mass", "vol")},
                (ORIGIN3, DX3, RES3, order, DT, w["gravity"], w["drag"], w["mass_threshold"], w["wall_kind"],
                 w["wall_band"], False))
    raise AssertionError(op)


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    scale = float(b.abs().max()) if b.numel() else 0.0
    return float((a - b).abs().max()) / max(scale, 1e-300) if b.numel() else 0.0


# ------------------------------------------------------------------------------------------------ 3D


@pytest.mark.parametrize("order", [2, 3], ids=["quadratic", "cubic"])
@pytest.mark.parametrize("op", ["p2g", "g2p", "p2g_mass", "substep"])
def test_3d_ops_match_the_reference_in_float64(op, order):
    """Forward values and the gradients of a random weighted sum of the outputs, kernels against the twin."""
    p = particles3(80, order, seed=2)
    tensors, params = inputs3(op, p, order)
    results = {}
    for backend in ("compiled", "reference"):
        leaves = {k: t.detach().clone().requires_grad_(True) for k, t in tensors.items()}
        out = getattr(mpmtorch, op)(*leaves.values(), *params, backend=backend)
        out = out if isinstance(out, tuple) else (out,)
        gen = torch.Generator().manual_seed(9)
        cots = [torch.randn(o.shape, generator=gen, dtype=f64) for o in out]
        grads = torch.autograd.grad(out, list(leaves.values()), cots, allow_unused=True)
        results[backend] = ([o.detach() for o in out],
                            [torch.zeros_like(t) if g is None else g for g, t in zip(grads, leaves.values())])
    (out_c, grad_c), (out_r, grad_r) = results["compiled"], results["reference"]
    for i, (a, b) in enumerate(zip(out_c, out_r)):
        assert a.shape == b.shape and rel(a, b) <= 1e-12, f"{op} output {i}: {rel(a, b):.2e}"
    for name, a, b in zip(tensors, grad_c, grad_r):
        assert rel(a, b) <= 1e-11, f"{op} grad_{name}: {rel(a, b):.2e}"


def test_3d_substep_gradcheck():
    p = particles3(8, 2, seed=4)
    tensors, params = inputs3("substep", p, 2)
    leaves = tuple(t.detach().clone().requires_grad_(True) for t in tensors.values())
    assert torch.autograd.gradcheck(lambda *a: torch.ops.mpmtorch.substep(*a, *params), leaves, eps=1e-6,
                                    atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("entry", ["public", "ops"])
def test_3d_stress_is_built(entry):
    # Issue #11: F [N, 3, 3] is accepted (more in tests/test_stress3d.py); the rest state is stress-free.
    n = 4
    F = torch.eye(3, dtype=f64).repeat(n, 1, 1)
    args = (F, torch.ones(n, dtype=f64), torch.ones(n, dtype=f64), torch.zeros(n, dtype=torch.int32))
    fn = mpmtorch.kirchhoff_stress if entry == "public" else torch.ops.mpmtorch.kirchhoff_stress
    assert fn(*args).abs().max().item() == 0.0


def test_3d_out_of_grid_is_typed_and_named():
    p = particles3(50, 2)
    p["x"][31, 2] = ORIGIN3[2] + DX3 * (RES3[2] - 1.2)
    tensors, params = inputs3("substep", p, 2)
    with pytest.raises(errors.OutOfGridError) as info:
        mpmtorch.substep(*tensors.values(), *params)
    assert (info.value.op, info.value.argument, info.value.index) == ("mpmtorch.substep", "x", 31)


# ------------------------------------------------------------------------------------------------ typed errors


def _kw2(n=20, seed=0):
    g = GRID_SMALL
    ps = make_particles(n=n, grid=g, order=2, seed=seed)
    return ps, dict(origin=list(g.origin), dx=g.dx, res=list(g.res), order=2)


SUBSTEP_TAIL = dict(dt=1e-3, gravity=[0.0, -9.8], drag=0.0, mass_threshold=1e-9, wall_kind=[2, 2, 1, 1],
                    wall_band=[2, 2, 2, 2], clamp=False)


@pytest.mark.parametrize("backend", mpmtorch.BACKENDS)
def test_typed_errors_carry_op_argument_and_index(backend):
    ps, grid = _kw2()
    x = ps.x.clone()
    x[7, 0] = 100.0
    with pytest.raises(errors.OutOfGridError) as info:
        mpmtorch.p2g_mass(x, ps.mass, **grid, backend=backend)
    e = info.value
    assert isinstance(e, errors.OpError) and isinstance(e, ValueError)
    assert e.op.endswith("p2g_mass") and e.argument == "x" and e.index == 7 and e.kind == "out_of_grid"
    assert "particle 7" in str(e) and "p2g_mass" in str(e)
    x[3, 1] = math.nan
    with pytest.raises(errors.NonFiniteInputError) as info:
        mpmtorch.g2p(torch.zeros(*GRID_SMALL.res, 2, dtype=f64), x, grid["origin"], grid["dx"], 2, backend=backend)
    assert (info.value.argument, info.value.index) == ("x", 3)

    F = torch.eye(2, dtype=f64).repeat(6, 1, 1)
    F[4, 0, 0] = -1.0
    material = torch.ones(6, dtype=torch.int32)
    ones = torch.ones(6, dtype=f64)
    with pytest.raises(errors.UndefinedStressError) as info:
        mpmtorch.kirchhoff_stress(F, ones, ones, material, backend=backend)
    assert (info.value.argument, info.value.index) == ("F", 4)
    material[2] = 9
    with pytest.raises(errors.InvalidMaterialError) as info:
        mpmtorch.kirchhoff_stress(F, ones, ones, material, backend=backend)
    assert (info.value.argument, info.value.index) == ("material", 2)


def test_non_finite_output_names_the_output():
    ps, grid = _kw2()
    C = ps.C.clone()
    C[11] = math.inf  # inputs other than x are not checked: the grid momentum, then v' near particle 11, are not
    with pytest.raises(errors.NonFiniteOutputError) as info:
        mpmtorch.substep(ps.x, ps.v, C, ps.F, ps.stress, ps.mass, ps.vol, **grid, **SUBSTEP_TAIL)
    assert info.value.op == "mpmtorch.substep" and info.value.argument in ("v_new", "C_new", "F_new")
    assert 0 <= info.value.index < ps.n


def test_last_status_tables_match_the_kernels():
    """The ops layer's numbering of kinds and arguments is the C++ one (csrc/op_status.h)."""
    header = (ROOT / "csrc" / "op_status.h").read_text()
    kinds = dict((int(v), k) for k, v in re.findall(r"k(\w+) = (\d+),", header.split("enum class StatusArg")[0]))
    camel = {name: "".join(w.capitalize() for w in name.split("_")) for name in errors.STATUS_KINDS.values()}
    assert {i: camel[n] for i, n in errors.STATUS_KINDS.items()} == kinds
    args = re.findall(r"k(\w+) = (\d+)", header.split("enum class StatusArg")[1].split("};")[0])
    spelled = {"None": None, "X": "x", "F": "F", "Material": "material", "VNew": "v_new", "CNew": "C_new",
               "FNew": "F_new"}
    assert {int(v): spelled[k] for k, v in args} == errors.STATUS_ARGUMENTS
    # A successful call clears the status of an earlier failure.
    ps, grid = _kw2()
    x = ps.x.clone()
    x[2, 0] = 100.0
    with pytest.raises(ValueError):
        torch.ops.mpmtorch.p2g_mass(x, ps.mass, *grid.values())
    assert errors.last_status() == ("out_of_grid", "x", 2)
    torch.ops.mpmtorch.p2g_mass(ps.x, ps.mass, *grid.values())
    assert errors.last_status() == ("ok", None, -1)


def test_simulator_maps_typed_errors_without_reading_messages():
    text = (ROOT / "mpmtorch" / "physics" / "simulator.py").read_text()
    assert " in msg" not in text and "str(exc)" not in text
    grid = mpmtorch.Grid.square(16)
    x = torch.tensor([[0.5, 0.5], [0.01, 0.5]], dtype=f64)
    body = mpmtorch.Particles.uniform(x, 1.0, grid.dx ** 2 / 4, 1e3, 0.3)
    with pytest.raises(OutOfDomainError) as info:
        mpmtorch.Simulator(grid, dt=1e-4, out_of_domain="error").rollout(body, 2)
    assert info.value.step == 0 and info.value.quantity == "x"
    assert isinstance(info.value.__cause__, errors.OutOfGridError)
    body.x = x.clone()
    body.x[1, 0] = math.nan
    with pytest.raises(NonFiniteError) as info:
        mpmtorch.Simulator(grid, dt=1e-4).rollout(body, 2)
    assert info.value.step == 0 and info.value.quantity == "x"
    body.x = torch.tensor([[0.5, 0.5], [0.4, 0.5]], dtype=f64)
    body.F = torch.tensor([[[1.0, 0.0], [0.0, 1.0]], [[1.0, 0.0], [0.0, -1.0]]], dtype=f64)
    with pytest.raises(SimulationError) as info:
        mpmtorch.Simulator(grid, [mpmtorch.NeoHookean()], dt=1e-4).rollout(body, 2)
    assert info.value.step == 0 and info.value.quantity == "F"
    assert isinstance(info.value.__cause__, errors.UndefinedStressError)


# ------------------------------------------------------------------------------------------------ grid size


HUGE_RES = [[4, 2 ** 62], [4, 2 ** 62 + 1], [2 ** 32, 2 ** 32], [2 ** 32 + 1, 4], [2 ** 15 + 1, 2 ** 15]]


@pytest.mark.parametrize("entry", ["public", "ops"])
@pytest.mark.parametrize("res", HUGE_RES, ids=lambda r: "x".join(str(v) for v in r))
@pytest.mark.parametrize("op", ["substep", "p2g", "p2g_mass"])
def test_huge_grids_are_refused_naming_the_limit(op, res, entry):
    """res = [4, 2**62] used to segfault, [4, 2**62 + 1] to return garbage, [2**32, 2**32] to hang, [2**32 + 1, 4]
    to allocate 22 GB before bad_alloc: the node count is a checked product with a stated limit."""
    ps, grid = _kw2()
    grid["res"] = res
    if op == "substep":
        args = (ps.x, ps.v, ps.C, ps.F, ps.stress, ps.mass, ps.vol, *grid.values(), *SUBSTEP_TAIL.values())
    elif op == "p2g":
        args = (ps.x, ps.v, ps.C, ps.stress, ps.mass, ps.vol, *grid.values(), 1e-3)
    else:
        args = (ps.x, ps.mass, *grid.values())
    fn = getattr(mpmtorch, op) if entry == "public" else getattr(torch.ops.mpmtorch, op)
    with pytest.raises(ValueError, match=rf"mpmtorch\.{op}: res .* has more than 2\*\*30 nodes, the largest grid"):
        fn(*args)
    assert MAX_GRID_NODES == 2 ** 30


# ------------------------------------------------------------------------------------------------ op validation


BAD_SCALARS = [
    ("substep", "mass_threshold", math.nan, r"mass_threshold must be a number >= 0"),
    ("substep", "mass_threshold", -1.0, r"mass_threshold must be a number >= 0"),
    ("substep", "drag", 1000.0, r"drag must satisfy 0 <= dt \* drag < 1"),
    ("substep", "drag", -1.0, r"drag must satisfy 0 <= dt \* drag < 1"),
    ("substep", "dt", math.nan, r"dt must be a finite number >= 0"),
    ("substep", "dt", -1e-3, r"dt must be a finite number >= 0"),
    ("substep", "dt", math.inf, r"dt must be a finite number >= 0"),
    ("substep", "gravity", [0.0, math.nan], r"gravity must be finite"),
    ("p2g", "dt", math.nan, r"dt must be a finite number >= 0"),
    ("p2g", "dt", -1.0, r"dt must be a finite number >= 0"),
]


@pytest.mark.parametrize("entry", ["public-compiled", "public-reference", "ops"])
@pytest.mark.parametrize("op,name,value,fragment", BAD_SCALARS, ids=lambda v: str(v)[:24])
def test_registered_ops_refuse_what_the_wrappers_refuse(op, name, value, fragment, entry):
    """The same words from the C++ op as from the Python wrapper, each a ValueError naming the argument."""
    ps, grid = _kw2()
    if op == "substep":
        kw = dict(x=ps.x, v=ps.v, C=ps.C, F=ps.F, stress=ps.stress, mass=ps.mass, vol=ps.vol, **grid, **SUBSTEP_TAIL)
    else:
        kw = dict(x=ps.x, v=ps.v, C=ps.C, stress=ps.stress, mass=ps.mass, vol=ps.vol, **grid, dt=1e-3)
    kw[name] = value
    if entry == "ops":
        fn = getattr(torch.ops.mpmtorch, op)
    else:
        backend = entry.split("-")[1]
        fn = lambda **k: getattr(mpmtorch, op)(**k, backend=backend)  # noqa: E731
    with pytest.raises(ValueError, match=rf"mpmtorch\.{op}: {fragment}"):
        fn(**kw)


# ------------------------------------------------------------------------------------------------ params


def test_substep_params_builds_the_schema_tail_once():
    tail = ([0.0, 0.0], 0.0625, [17, 17], 2, 1e-4, [0.0, -9.8], 0.0, 1e-9, [1, 1, 1, 1], [3, 3, 3, 3], True, 1)
    params = SubstepParams.build(*tail)
    assert params.args() == tail and params.args() is params.args()
    assert params.dim == 2 and params.grid.res == (17, 17) and params.update.gravity == (0.0, -9.8)
    schema = torch.ops.mpmtorch.substep.default._schema
    assert [a.name for a in schema.arguments[7:]] == ["origin", "dx", "res", "order", "dt", "gravity", "drag",
                                                     "mass_threshold", "wall_kind", "wall_band", "clamp",
                                                     "tiles"]
    with pytest.raises(ValueError, match=r"mpmtorch\.substep: drag must satisfy"):
        SubstepParams.build(*tail[:6], 1e5, *tail[7:])
    # The fake kernels and the twin take the same tail.
    ps, _ = _kw2()
    meta = torch.ops.mpmtorch.substep(*(t.to("meta") for t in (ps.x, ps.v, ps.C, ps.F, ps.stress, ps.mass,
                                                              ps.vol)), *SubstepParams.build(
        list(GRID_SMALL.origin), GRID_SMALL.dx, list(GRID_SMALL.res), 2, *tail[4:]).args())
    assert [m.shape for m in meta] == [ps.x.shape, ps.v.shape, ps.C.shape, ps.F.shape]
    out = reference.substep(ps.x, ps.v, ps.C, ps.F, ps.stress, ps.mass, ps.vol, *SubstepParams.build(
        list(GRID_SMALL.origin), GRID_SMALL.dx, list(GRID_SMALL.res), 2, *tail[4:]).args())
    assert out[0].shape == ps.x.shape


def test_no_private_autograd_api_in_the_ops_layer():
    for path in (ROOT / "mpmtorch" / "ops").glob("*.py"):
        assert "_AutoDispatchBelowAutograd" not in path.read_text(), path
