"""Bad input to every op: a ValueError or TypeError that names the op and the argument, never a crash, never a
silent wrong answer. Each case runs through the public function (both backends) and through the direct
``torch.ops.mpmtorch.*`` call, whose C++ checks guard callers that skip the Python layer.

Known defects are strict xfails (their reason says file and behaviour): they turn into failures once fixed, so the
marker is removed with the fix.
"""

from __future__ import annotations

import math

import pytest
import torch

import mpmtorch
from mpmtorch.ops.stencil import margins

from conftest import GRID_SMALL, backward_args, make_particles, schema_names

ENTRIES = ["public-compiled", "public-reference", "ops"]
N = 20
ORDER = 2


def valid_kwargs(op: str, n: int = N, seed: int = 0, dtype=torch.float64) -> dict:
    """Keyword arguments of a valid call (the public functions, the reference twins and the op schemas share names)."""
    g = GRID_SMALL
    ps = make_particles(n=n, grid=g, order=ORDER, dtype=dtype, seed=seed)
    grid = dict(origin=list(g.origin), dx=g.dx)
    if op == "p2g":
        return dict(x=ps.x, v=ps.v, C=ps.C, stress=ps.stress, mass=ps.mass, vol=ps.vol, **grid, res=list(g.res),
                    order=ORDER, dt=1e-3)
    if op == "g2p":
        return dict(grid_v=torch.zeros(*g.res, 2, dtype=dtype), x=ps.x, **grid, order=ORDER)
    if op == "p2g_mass":
        return dict(x=ps.x, mass=ps.mass, **grid, res=list(g.res), order=ORDER)
    if op == "kirchhoff_stress":
        return dict(F=ps.F, mu=ps.mu, lam=ps.lam, material=torch.zeros(n, dtype=torch.int32))
    if op == "substep":
        return dict(x=ps.x, v=ps.v, C=ps.C, F=ps.F, stress=ps.stress, mass=ps.mass, vol=ps.vol, **grid,
                    res=list(g.res), order=ORDER, dt=1e-3, gravity=[0.0, -9.8], drag=0.0, mass_threshold=1e-9,
                    wall_kind=[2, 2, 1, 1], wall_band=[2, 2, 2, 2], clamp=False, tiles=1)
    raise AssertionError(op)


def invoke(op: str, entry: str, kw: dict):
    if entry == "public-compiled":
        return getattr(mpmtorch, op)(**kw, backend="compiled")
    if entry == "public-reference":
        return getattr(mpmtorch, op)(**kw, backend="reference")
    return getattr(torch.ops.mpmtorch, op)(**kw)


def op_pattern(op: str, fragment: str) -> str:
    """Regex: the op's name (the reference twin's name under backend='reference'), then `fragment`."""
    return rf"mpmtorch\.(reference\.)?{op}: {fragment}"


pytestmark = pytest.mark.usefixtures("one_thread")


# ------------------------------------------------------------------------------------------------ mutations


def _set(name, value_fn):
    def mutate(kw):
        kw[name] = value_fn(kw)

    return mutate


def _wrong_shape(name):
    def fn(kw):
        t = kw[name]
        return torch.zeros(*t.shape[:-1], t.shape[-1] + 1, dtype=t.dtype) if t.dim() > 1 else torch.zeros(
            t.shape[0] + 1, dtype=t.dtype)

    return _set(name, fn)


def _non_contiguous(name):
    def fn(kw):
        t = kw[name]
        if t.dim() >= 2:  # same shape, transposed strides (every tensor here has shape[0] != shape[1])
            return t.transpose(0, 1).contiguous().transpose(0, 1)
        return torch.stack([t, t], dim=1)[:, 0]  # stride 2

    return _set(name, fn)


def _outside(index, axis, xi):
    def mutate(kw):
        x = kw["x"].clone()
        x[index, axis] = GRID_SMALL.origin[axis] + xi * GRID_SMALL.dx
        kw["x"] = x

    return mutate


def _position(index, value):
    def mutate(kw):
        x = kw["x"].clone()
        x[index, 0] = value
        kw["x"] = x

    return mutate


PARTICLE_TENSORS = {
    "p2g": ["v", "C", "stress", "mass", "vol"],
    "g2p": ["grid_v"],
    "p2g_mass": ["mass"],
    "kirchhoff_stress": ["mu", "lam"],
    "substep": ["v", "C", "F", "stress", "mass", "vol"],
}
POSITION_OPS = ["p2g", "g2p", "p2g_mass", "substep"]
GRID_OPS = ["p2g", "p2g_mass", "substep"]  # take res


def _hi_edge(axis):
    return GRID_SMALL.res[axis] - margins(ORDER)[1]


# (op, label, mutate, exception, regex fragment after "<op>: ")
CASES = []
for _op in POSITION_OPS:
    CASES += [
        (_op, "x-shape", _set("x", lambda kw: torch.zeros(N, 4, dtype=kw["x"].dtype)), ValueError,
         r"(x must have shape|only 2D is built \(x must be \[N, 2\]\))"),
        (_op, "x-1d", _set("x", lambda kw: kw["x"][:, 0].contiguous()), ValueError, r"x must have shape"),
        (_op, "x-int", _set("x", lambda kw: kw["x"].to(torch.int64)), TypeError, r"x must be float32 or float64"),
        (_op, "x-noncontiguous", _set("x", lambda kw: torch.stack([kw["x"][:, 0], kw["x"][:, 1]], dim=0).t()),
         ValueError, r"x must be contiguous"),
        (_op, "outside-low", _outside(5, 0, margins(ORDER)[0] - 0.25), ValueError, r"particle 5 at x = .*outside"),
        (_op, "outside-high-edge", _outside(7, 1, _hi_edge(1)), ValueError, r"particle 7 at x = .*outside"),
        (_op, "outside-far", _position(4, 1e300), ValueError, r"particle 4 at x = .*outside"),
        (_op, "outside-negative-far", _position(4, -1e300), ValueError, r"particle 4 at x = .*outside"),
        (_op, "x-nan", _position(3, math.nan), ValueError, r"particle 3 has a non-finite position"),
        (_op, "x-inf", _position(3, math.inf), ValueError, r"particle 3 has a non-finite position"),
        (_op, "x-neg-inf", _position(3, -math.inf), ValueError, r"particle 3 has a non-finite position"),
        (_op, "order-4", _set("order", lambda kw: 4), ValueError, r"order must be 2 \(quadratic\) or 3"),
        (_op, "order-1", _set("order", lambda kw: 1), ValueError, r"order must be 2 \(quadratic\) or 3"),
        (_op, "dx-zero", _set("dx", lambda kw: 0.0), ValueError, r"dx must be a positive finite number"),
        (_op, "dx-negative", _set("dx", lambda kw: -0.0625), ValueError, r"dx must be a positive finite number"),
        (_op, "dx-nan", _set("dx", lambda kw: math.nan), ValueError, r"dx must be a positive finite number"),
        (_op, "dx-inf", _set("dx", lambda kw: math.inf), ValueError, r"dx must be a positive finite number"),
        (_op, "origin-length", _set("origin", lambda kw: [0.0]), ValueError, r"origin must have 2 entries"),
    ]
for _op, _names in PARTICLE_TENSORS.items():
    for _name in _names:
        CASES += [
            (_op, f"{_name}-shape", _wrong_shape(_name), ValueError, rf"{_name} must (have|be a tensor of) shape"),
            (_op, f"{_name}-float32", _set(_name, lambda kw, n=_name: kw[n].float()), TypeError,
             rf"{_name} must have dtype"),
            (_op, f"{_name}-noncontiguous", _non_contiguous(_name), ValueError, rf"{_name} must be contiguous"),
            (_op, f"{_name}-meta", _set(_name, lambda kw, n=_name: kw[n].to("meta")), ValueError,
             rf"{_name} must be on cpu"),
        ]
for _op in GRID_OPS:
    CASES += [
        (_op, "res-length", _set("res", lambda kw: [12]), ValueError, r"res must have 2 entries"),
        (_op, "res-negative", _set("res", lambda kw: [-1, 10]), ValueError, r"(every )?res"),
    ]
CASES += [
    ("g2p", "grid_v-2d", _set("grid_v", lambda kw: torch.zeros(*GRID_SMALL.res, dtype=torch.float64)), ValueError,
     r"grid_v must"),
    ("kirchhoff_stress", "F-shape", _set("F", lambda kw: torch.zeros(N, 4, 4, dtype=torch.float64)), ValueError,
     r"F must .*shape \[N, 2, 2\]"),
    ("kirchhoff_stress", "F-int", _set("F", lambda kw: kw["F"].to(torch.int32)), TypeError,
     r"F must be float32 or float64"),
    ("kirchhoff_stress", "F-noncontiguous", _set("F", lambda kw: kw["F"].transpose(1, 2)), ValueError,
     r"F must be contiguous"),
    ("kirchhoff_stress", "material-int64", _set("material", lambda kw: kw["material"].long()), TypeError,
     r"material must be .*int32"),
    ("kirchhoff_stress", "material-shape", _set("material", lambda kw: torch.zeros(N + 1, dtype=torch.int32)),
     ValueError, r"material must .*\[20\]"),
    ("kirchhoff_stress", "material-id", _set("material", lambda kw: torch.full((N,), 7, dtype=torch.int32)),
     ValueError, r".*material id"),
    ("substep", "gravity-length", _set("gravity", lambda kw: [0.0, -9.8, 0.0]), ValueError,
     r"gravity must have 2 entries"),
    ("substep", "wall_kind-length", _set("wall_kind", lambda kw: [2, 2, 1]), ValueError,
     r"wall_kind must have 4 entries"),
    ("substep", "wall_kind-value", _set("wall_kind", lambda kw: [2, 5, 1, 1]), ValueError,
     r"wall_kind entries must be 0 \(none\), 1 \(slip\) or 2 \(sticky\)"),
    ("substep", "wall_band-negative", _set("wall_band", lambda kw: [2, -1, 2, 2]), ValueError,
     r"wall_band entries must be >= 0"),
]

def _xfail_reason(op: str, label: str, entry: str) -> str | None:
    """Known defects, as strict xfails naming file and behaviour (none open at the moment)."""
    return None


def _params():
    out = []
    for op, label, mutate, exc, frag in CASES:
        for entry in ENTRIES:
            reason = _xfail_reason(op, label, entry)
            marks = [pytest.mark.xfail(strict=True, reason=reason)] if reason else []
            out.append(pytest.param(op, label, mutate, exc, frag, entry, marks=marks, id=f"{op}-{label}-{entry}"))
    return out


@pytest.mark.parametrize("op,label,mutate,exc,fragment,entry", _params())
def test_bad_input_raises_naming_op_and_argument(op, label, mutate, exc, fragment, entry):
    kw = valid_kwargs(op)
    invoke(op, entry, dict(kw))  # the unmutated call is valid
    mutate(kw)
    with pytest.raises(exc, match=op_pattern(op, fragment)):
        invoke(op, entry, kw)


# ------------------------------------------------------------------------------------------------ public-only args


@pytest.mark.parametrize("op", ["p2g", "g2p", "p2g_mass", "kirchhoff_stress", "substep"])
@pytest.mark.parametrize("backend", ["cuda", "Compiled", "", None])
def test_bad_backend(op, backend):
    with pytest.raises(ValueError, match=rf"mpmtorch\.{op}: backend must be one of \('compiled', 'reference'\)"):
        getattr(mpmtorch, op)(**valid_kwargs(op), backend=backend)


@pytest.mark.parametrize("backend", mpmtorch.BACKENDS)
@pytest.mark.parametrize("op", ["p2g", "g2p", "p2g_mass", "kirchhoff_stress", "substep"])
def test_non_tensor_inputs(op, backend):
    kw = valid_kwargs(op)
    first = next(iter(kw))
    kw[first] = kw[first].tolist()
    with pytest.raises((TypeError, ValueError), match=rf"mpmtorch\.{op}: {first} must be a"):
        getattr(mpmtorch, op)(**kw, backend=backend)


@pytest.mark.parametrize("backend", mpmtorch.BACKENDS)
@pytest.mark.parametrize("op", GRID_OPS)
def test_res_smaller_than_stencil(op, backend):
    kw = valid_kwargs(op)
    kw["res"] = [2, 10]
    with pytest.raises(ValueError, match=rf"mpmtorch\.{op}: every res entry must be at least 3"):
        getattr(mpmtorch, op)(**kw, backend=backend)


@pytest.mark.parametrize("backend", mpmtorch.BACKENDS)
def test_g2p_grid_smaller_than_stencil(backend):
    kw = valid_kwargs("g2p")
    kw["grid_v"] = torch.zeros(2, 2, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"mpmtorch\.g2p: every res entry must be at least 3"):
        mpmtorch.g2p(**kw, backend=backend)


@pytest.mark.parametrize("op", GRID_OPS)
def test_order_of_wrong_type_names_the_argument(op):
    kw = valid_kwargs(op)
    kw["order"] = "2"
    with pytest.raises((TypeError, ValueError), match=rf"mpmtorch\.{op}: order"):
        getattr(mpmtorch, op)(**kw)


@pytest.mark.parametrize("op", POSITION_OPS)
def test_origin_of_wrong_type_names_the_argument(op):
    kw = valid_kwargs(op)
    kw["origin"] = [0.0, "a"]
    with pytest.raises((TypeError, ValueError), match=rf"mpmtorch\.{op}: origin"):
        getattr(mpmtorch, op)(**kw)


# ------------------------------------------------------------------------------------------------ CUDA tensors


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
@pytest.mark.parametrize("op", ["p2g", "g2p", "p2g_mass", "kirchhoff_stress", "substep"])
def test_cuda_tensor_mixed_with_cpu(op):
    kw = valid_kwargs(op)
    name = PARTICLE_TENSORS[op][0]
    kw[name] = kw[name].cuda()
    with pytest.raises(ValueError, match=rf"mpmtorch\.{op}: {name} must be on cpu"):
        getattr(mpmtorch, op)(**kw)


# ------------------------------------------------------------------------------------------------ backward ops


def _backward_cases():
    cases = [
        ("p2g", "grad_grid_mass", lambda kw: torch.zeros(3, 3, dtype=torch.float64), ValueError,
         r"grad_grid_mass must have shape"),
        ("p2g", "grad_grid_momentum", lambda kw: torch.zeros(*GRID_SMALL.res, 2, dtype=torch.float32), TypeError,
         r"grad_grid_momentum must have dtype"),
        ("g2p", "grad_v", lambda kw: torch.zeros(N + 1, 2, dtype=torch.float64), ValueError,
         r"grad_v must have shape"),
        ("g2p", "grad_C", lambda kw: torch.zeros(N, 2, 2, dtype=torch.float32), TypeError, r"grad_C must have dtype"),
        ("p2g_mass", "grad_grid_mass", lambda kw: torch.zeros(*GRID_SMALL.res, 2, dtype=torch.float64), ValueError,
         r"grad_grid_mass must have shape"),
        ("kirchhoff_stress", "grad_tau", lambda kw: torch.zeros(N, 2, dtype=torch.float64), ValueError,
         r"grad_tau must have shape"),
        ("substep", "grad_F_new", lambda kw: torch.zeros(N, 2, 3, dtype=torch.float64), ValueError,
         r"grad_F_new must have shape"),
        ("substep", "grad_x_new", lambda kw: torch.zeros(N, 2, dtype=torch.int32), TypeError,
         r"grad_x_new must have dtype"),
        # The saved forward outputs the substep backward takes instead of recomputing G2P.
        ("substep", "v_new", lambda kw: torch.zeros(N, 3, dtype=torch.float64), ValueError, r"v_new must have shape"),
        ("substep", "C_new", lambda kw: kw["C_new"].float(), TypeError, r"C_new must have dtype"),
    ]
    return [pytest.param(*c, id=f"{c[0]}_backward-{c[1]}") for c in cases]


def _backward_kwargs(op):
    return dict(zip(schema_names(f"{op}_backward"), backward_args(op, valid_kwargs(op))))


@pytest.mark.parametrize("op,name,value,exc,fragment", _backward_cases())
def test_backward_op_bad_cotangent(op, name, value, exc, fragment):
    kw = _backward_kwargs(op)
    getattr(torch.ops.mpmtorch, f"{op}_backward")(**kw)  # valid as built
    kw[name] = value(kw)
    with pytest.raises(exc, match=rf"mpmtorch\.{op}_backward: {fragment}"):
        getattr(torch.ops.mpmtorch, f"{op}_backward")(**kw)


@pytest.mark.parametrize("op", POSITION_OPS)
def test_backward_op_particle_outside(op):
    kw = _backward_kwargs(op)
    x = kw["x"].clone()
    x[6, 0] = 100.0
    kw["x"] = x
    with pytest.raises(ValueError, match=rf"mpmtorch\.{op}_backward: particle 6 at x = .*outside"):
        getattr(torch.ops.mpmtorch, f"{op}_backward")(**kw)


# ------------------------------------------------------------------------------------------------ many particles


@pytest.mark.parametrize("entry", ["public-compiled", "public-reference", "ops"])
@pytest.mark.parametrize("op", POSITION_OPS)
def test_first_bad_particle_is_named_with_threads(op, entry, restore_threads):
    torch.set_num_threads(2)
    kw = valid_kwargs(op, n=20000, seed=1)
    x = kw["x"].clone()
    x[15000, 1] = -5.0
    x[7000, 0] = 5.0
    x[12000, 0] = math.nan
    kw["x"] = x
    if entry == "public-reference" and op == "substep":  # see _REFERENCE_SUBSTEP_NAME_BUG
        pattern = r"mpmtorch\.reference\.(substep|p2g): particle 7000 at x"
    else:
        pattern = op_pattern(op, r"particle 7000 at x")
    with pytest.raises(ValueError, match=pattern):
        invoke(op, entry, kw)


@pytest.mark.parametrize("entry", ENTRIES)
def test_neo_hookean_first_bad_particle_is_named_with_threads(entry, restore_threads):
    torch.set_num_threads(2)
    n = 20000
    F = torch.eye(2, dtype=torch.float64).repeat(n, 1, 1)
    F[9000, 0, 0] = -1.0
    F[3000, 1, 1] = 0.0
    kw = dict(F=F, mu=torch.ones(n, dtype=torch.float64), lam=torch.ones(n, dtype=torch.float64),
              material=torch.ones(n, dtype=torch.int32))
    with pytest.raises(ValueError, match=op_pattern("kirchhoff_stress", r"neo-Hookean .*particle 3000 has J")):
        invoke("kirchhoff_stress", entry, kw)


# ------------------------------------------------------------------------------------------------ empty input


@pytest.mark.parametrize("backend", mpmtorch.BACKENDS)
@pytest.mark.parametrize("op", POSITION_OPS)
def test_empty_input_still_validates_arguments_public(op, backend):
    kw = valid_kwargs(op, n=0)
    kw["order"] = 4
    with pytest.raises(ValueError, match=rf"mpmtorch\.{op}: order must be 2"):
        getattr(mpmtorch, op)(**kw, backend=backend)


@pytest.mark.parametrize("op", POSITION_OPS)
def test_empty_input_still_validates_arguments_ops(op):
    kw = valid_kwargs(op, n=0)
    kw["order"] = 4
    kw["dx"] = -1.0
    with pytest.raises(ValueError, match=rf"mpmtorch\.{op}: (order|dx)"):
        getattr(torch.ops.mpmtorch, op)(**kw)


@pytest.mark.parametrize("entry", ENTRIES)
@pytest.mark.parametrize("op", ["p2g", "g2p", "p2g_mass", "kirchhoff_stress", "substep"])
def test_empty_input_is_valid(op, entry):
    kw = valid_kwargs(op, n=0)
    out = invoke(op, entry, kw)
    out = out if isinstance(out, tuple) else (out,)
    assert all(bool(torch.isfinite(o).all()) for o in out)
