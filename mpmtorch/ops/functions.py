"""Public transfer and material ops: input validation, typed errors, fake kernels and backend selection.

Each op exists as ``torch.ops.mpmtorch.<name>`` (compiled kernels; its derivative is its backward op, registered
once for every caller in csrc/autograd.cpp, so opcheck and torch.compile see both) and as a pure-torch twin in
:mod:`mpmtorch.ops.reference` with the same signature. The functions below validate their inputs, name the op and
the argument in every error, and dispatch on ``backend``: ``"compiled"`` (default) or ``"reference"``. A failure
inside a kernel (a particle outside the grid, a non-finite input or output, an undefined stress) is raised as a
typed :class:`mpmtorch.ops.errors.OpError` carrying op, argument and index, by both backends.

Shapes (N particles, D = 2 or 3 dimensions for the transfers and the substep, D = 2 for the stress, a grid of
``res`` nodes per axis):
  x [N, D] positions (world units), v [N, D] velocities (units/s), C [N, D, D] APIC affine velocity (1/s),
  stress [N, D, D] Kirchhoff stress tau = P F^T (pressure units times volume ratio), mass [N], vol [N] (area in 2D),
  grid mass [*res], grid momentum / velocity [*res, D]. origin [D] and dx are world units, dt seconds.

Devices: every op has a CPU and (when built with CUDA) a CUDA kernel. The CPU kernels are deterministic. On CUDA the
scatters (p2g, p2g_mass, the grid gradient in g2p_backward, substep and substep_backward) add with atomics, so
their float32 and float64 results are not bit-reproducible from run to run; compare them with tolerances.

Particles outside the grid: every op raises :class:`~mpmtorch.ops.errors.OutOfGridError` naming the first particle
whose B-spline stencil leaves the grid (:class:`~mpmtorch.ops.errors.NonFiniteInputError` for a NaN/inf position);
it never clamps silently and never writes out of bounds. With the quadratic spline a particle must satisfy
0.5 <= (x - origin) / dx < res - 1.5 on every axis; with the cubic 1 <= ... < res - 2. The simulator offers clamping.
"""

from __future__ import annotations

from typing import Sequence

import torch

from . import errors
from . import extension as _extension
from . import reference
from .params import GridSpec, GridUpdate, SubstepParams, check_dt, check_tiles

__all__ = ["p2g", "g2p", "p2g_mass", "kirchhoff_stress", "substep", "substep_with", "substep_elastic",
           "substep_elastic_with", "rollout_elastic", "rollout_elastic_with", "BACKENDS"]

BACKENDS = ("compiled", "reference")
DIMS = (2, 3)


# --------------------------------------------------------------------------------------------------- validation


def _check_backend(op: str, backend: str) -> None:
    if backend not in BACKENDS:
        raise ValueError(f"{op}: backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "compiled":
        _extension.require(op)


def _check_tensor(op: str, name: str, t, shape: Sequence[int], like: torch.Tensor | None = None) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{op}: {name} must be a torch.Tensor, got {type(t).__name__}")
    if like is None:
        if t.dtype not in (torch.float32, torch.float64):
            raise TypeError(f"{op}: {name} must be float32 or float64, got {t.dtype}")
    else:
        if t.dtype != like.dtype:
            raise TypeError(f"{op}: {name} must have dtype {like.dtype} (the dtype of x), got {t.dtype}")
        if t.device != like.device:
            raise ValueError(f"{op}: {name} must be on {like.device} (the device of x), got {t.device}")
    if tuple(t.shape) != tuple(shape):
        raise ValueError(f"{op}: {name} must have shape {list(shape)}, got {list(t.shape)}")
    if not t.is_contiguous():
        raise ValueError(f"{op}: {name} must be contiguous; call .contiguous() on it first")


def _check_positions(op: str, x) -> tuple[int, int]:
    """(N, D) of positions x [N, D], D in DIMS."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{op}: x must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() != 2 or x.shape[1] not in DIMS:
        raise ValueError(f"{op}: x must have shape [N, 2] or [N, 3], got {list(x.shape)}")
    _check_tensor(op, "x", x, x.shape)
    return x.shape[0], x.shape[1]


# --------------------------------------------------------------------------------------------------- compiled calls

_OPS: dict = {}  # name -> torch.ops.mpmtorch.<name>.default


def _compiled(name: str, tensors: dict, args: tuple):
    """torch.ops.mpmtorch.<name>(*tensors, *args), a kernel status raised as its typed OpError. Under a torch.func
    transform (grad, vjp, vmap) the call goes through :class:`_FuncTorchOp` instead (see there)."""
    op = _OPS.get(name)
    if op is None:
        op = _OPS[name] = getattr(torch.ops.mpmtorch, name).default
    try:
        if torch._C._functorch.maybe_current_level() is not None:
            return _FuncTorchOp.apply(name, len(tensors), *tensors.values(), *args)
        return op(*tensors.values(), *args)
    except ValueError as exc:
        errors.raise_typed(f"mpmtorch.{name}", exc, tensors)


def _cotangent(g, like):
    return torch.zeros_like(like) if g is None else g.contiguous()


# name -> (backward op, its tensor arguments from (cotangents, inputs, outputs), how many inputs get a gradient: the
# first k, or a function placing the backward op's outputs at their inputs)
_BACKWARDS = {
    "p2g": ("p2g_backward", lambda g, i, o: (_cotangent(g[0], o[0]), _cotangent(g[1], o[1]), *i), 6),
    "g2p": ("g2p_backward", lambda g, i, o: (_cotangent(g[0], o[0]), _cotangent(g[1], o[1]), *i), 2),
    "p2g_mass": ("p2g_mass_backward", lambda g, i, o: (_cotangent(g[0], o[0]), *i), 2),
    "kirchhoff_stress": ("kirchhoff_stress_backward", lambda g, i, o: (_cotangent(g[0], o[0]), *i), 3),
    "substep": ("substep_backward", lambda g, i, o: (*(_cotangent(c, t) for c, t in zip(g, o)), o[1], o[2], *i), 7),
    # inputs x, v, C, F, mu, lam, material (no gradient), mass, vol
    "substep_elastic": ("substep_elastic_backward",
                        lambda g, i, o: (*(_cotangent(c, t) for c, t in zip(g, o)), o[1], o[2], *i),
                        lambda g: (*g[:6], None, *g[6:])),
}


class _FuncTorchOp(torch.autograd.Function):
    """The compiled ops under torch.func transforms. Their autograd is one C++ registration (csrc/autograd.cpp),
    which torch.func.grad refuses ("cannot use C++ torch::autograd::Function with functorch transforms"); this
    Python Function (setup_context style, which functorch supports) has the same derivative: the registered backward
    op, with the C++ autograd's arguments. Its vmap rule is generated: vmap runs the forward and backward ops through
    their batching rules (mpmtorch/ops/batching.py). Used only while a transform is active."""

    generate_vmap_rule = True

    @staticmethod
    def forward(name, n_tensors, *args):
        return _OPS[name](*args)

    @staticmethod
    def setup_context(ctx, inputs, output):
        name, n_tensors, *args = inputs
        ctx.name, ctx.n_tensors, ctx.tail = name, n_tensors, tuple(args[n_tensors:])
        outs = output if isinstance(output, tuple) else (output,)
        ctx.save_for_backward(*args[:n_tensors], *outs)
        ctx.n_outputs = len(outs)

    @staticmethod
    def backward(ctx, *grads):
        saved = ctx.saved_tensors
        inputs, outputs = saved[:ctx.n_tensors], saved[ctx.n_tensors:]
        backward_name, build, n_grads = _BACKWARDS[ctx.name]
        op = _OPS.get(backward_name)
        if op is None:
            op = _OPS[backward_name] = getattr(torch.ops.mpmtorch, backward_name).default
        g = op(*build(grads, inputs, outputs), *ctx.tail)
        g = g if isinstance(g, tuple) else (g,)
        g = n_grads(g) if callable(n_grads) else g[:n_grads]
        return (None, None, *g, *([None] * (ctx.n_tensors - len(g))), *([None] * len(ctx.tail)))


# --------------------------------------------------------------------------------------------------- fake kernels


def _same_device(op: str, **tensors) -> None:
    """Fake kernels run whenever any input is a meta/fake tensor: refuse mixes, as the real kernels do."""
    (first, t0), *rest = tensors.items()
    for name, t in rest:
        if t.device != t0.device:
            raise ValueError(f"mpmtorch.{op}: {name} must be on {t0.device} (the device of {first}), got {t.device}")


def register() -> None:
    """Register the fake (meta) kernels of the compiled ops (called once by mpmtorch/__init__)."""
    @torch.library.register_fake("mpmtorch::p2g")
    def _(x, v, C, stress, mass, vol, origin, dx, res, order, dt):
        _same_device("p2g", x=x, v=v, C=C, stress=stress, mass=mass, vol=vol)
        D = x.shape[1]
        return x.new_empty(list(res)), x.new_empty(list(res) + [D])

    @torch.library.register_fake("mpmtorch::p2g_backward")
    def _(ggm, ggp, x, v, C, stress, mass, vol, origin, dx, res, order, dt):
        _same_device("p2g_backward", x=x, ggm=ggm, ggp=ggp, v=v, C=C, stress=stress, mass=mass, vol=vol)
        return (torch.empty_like(x), torch.empty_like(v), torch.empty_like(C), torch.empty_like(stress),
                torch.empty_like(mass), torch.empty_like(vol))

    @torch.library.register_fake("mpmtorch::g2p")
    def _(grid_v, x, origin, dx, order):
        _same_device("g2p", x=x, grid_v=grid_v)
        n, D = x.shape
        return x.new_empty(n, D), x.new_empty(n, D, D)

    @torch.library.register_fake("mpmtorch::g2p_backward")
    def _(grad_v, grad_C, grid_v, x, origin, dx, order):
        _same_device("g2p_backward", x=x, grad_v=grad_v, grad_C=grad_C, grid_v=grid_v)
        return torch.empty_like(grid_v), torch.empty_like(x)

    @torch.library.register_fake("mpmtorch::p2g_mass")
    def _(x, mass, origin, dx, res, order):
        _same_device("p2g_mass", x=x, mass=mass)
        return x.new_empty(list(res))

    @torch.library.register_fake("mpmtorch::p2g_mass_backward")
    def _(ggm, x, mass, origin, dx, res, order):
        _same_device("p2g_mass_backward", x=x, ggm=ggm, mass=mass)
        return torch.empty_like(x), torch.empty_like(mass)

    @torch.library.register_fake("mpmtorch::kirchhoff_stress")
    def _(F, mu, lam, material):
        _same_device("kirchhoff_stress", F=F, mu=mu, lam=lam, material=material)
        return torch.empty_like(F)

    @torch.library.register_fake("mpmtorch::kirchhoff_stress_backward")
    def _(grad_tau, F, mu, lam, material):
        _same_device("kirchhoff_stress_backward", F=F, grad_tau=grad_tau, mu=mu, lam=lam, material=material)
        return torch.empty_like(F), torch.empty_like(mu), torch.empty_like(lam)

    @torch.library.register_fake("mpmtorch::substep")
    def _(x, v, C, F, stress, mass, vol, *args):
        _same_device("substep", x=x, v=v, C=C, F=F, stress=stress, mass=mass, vol=vol)
        return torch.empty_like(x), torch.empty_like(v), torch.empty_like(C), torch.empty_like(F)

    @torch.library.register_fake("mpmtorch::substep_backward")
    def _(gx, gv, gC, gF, v_new, C_new, x, v, C, F, stress, mass, vol, *args):
        _same_device("substep_backward", x=x, gx=gx, gv=gv, gC=gC, gF=gF, v_new=v_new, C_new=C_new, v=v, C=C, F=F, stress=stress, mass=mass, vol=vol)
        return (torch.empty_like(x), torch.empty_like(v), torch.empty_like(C), torch.empty_like(F),
                torch.empty_like(stress), torch.empty_like(mass), torch.empty_like(vol))


    @torch.library.register_fake("mpmtorch::substep_elastic")
    def _(x, v, C, F, mu, lam, material, mass, vol, *args):
        _same_device("substep_elastic", x=x, v=v, C=C, F=F, mu=mu, lam=lam, material=material, mass=mass, vol=vol)
        return torch.empty_like(x), torch.empty_like(v), torch.empty_like(C), torch.empty_like(F)

    @torch.library.register_fake("mpmtorch::substep_elastic_backward")
    def _(gx, gv, gC, gF, v_new, C_new, x, v, C, F, mu, lam, material, mass, vol, *args):
        _same_device("substep_elastic_backward", x=x, gx=gx, gv=gv, gC=gC, gF=gF, v_new=v_new, C_new=C_new, v=v,
                     C=C, F=F, mu=mu, lam=lam, material=material, mass=mass, vol=vol)
        return (torch.empty_like(x), torch.empty_like(v), torch.empty_like(C), torch.empty_like(F),
                torch.empty_like(mu), torch.empty_like(lam), torch.empty_like(mass), torch.empty_like(vol))

    @torch.library.register_fake("mpmtorch::rollout_elastic")
    def _(x, v, C, F, mu, lam, material, mass, vol, *args):
        _same_device("rollout_elastic", x=x, v=v, C=C, F=F, mu=mu, lam=lam, material=material, mass=mass, vol=vol)
        return torch.empty_like(x), torch.empty_like(v), torch.empty_like(C), torch.empty_like(F)

    @torch.library.register_fake("mpmtorch::rollout_elastic_backward")
    def _(gx, gv, gC, gF, xs, vs, Cs, Fs, mu, lam, material, mass, vol, *args):
        _same_device("rollout_elastic_backward", gx=gx, gv=gv, gC=gC, gF=gF, mu=mu, lam=lam, material=material,
                     mass=mass, vol=vol)
        return (torch.empty_like(gx), torch.empty_like(gv), torch.empty_like(gC), torch.empty_like(gF),
                torch.empty_like(mu), torch.empty_like(lam), torch.empty_like(mass), torch.empty_like(vol))


class StressFunction:
    """``StressFunction.apply(F, mu, lam, material, ())``: the compiled stress op with typed errors, in the call form
    mpmtorch/physics/simulator.py uses."""

    @staticmethod
    def apply(F, mu, lam, material, args=()):
        return _compiled("kirchhoff_stress", {"F": F, "mu": mu, "lam": lam, "material": material}, ())


# --------------------------------------------------------------------------------------------------- public API


def p2g(x, v, C, stress, mass, vol, origin, dx, res, order: int = 2, dt: float = 0.0, *, backend: str = "compiled"):
    """Particle-to-grid transfer (MLS-MPM): grid mass [*res] and momentum [*res, D].

    Args:
        x: [N, D] positions (D = 2 or 3). v: [N, D] velocities. C: [N, D, D] APIC affine velocities.
        stress: [N, D, D] Kirchhoff stress tau; folded in as A = m C - dt vol D^-1 tau.
        mass: [N] masses. vol: [N] volumes (areas). origin: D floats. dx: node spacing. res: D ints.
        order: 2 (quadratic, D^-1 = 4/dx^2) or 3 (cubic, D^-1 = 3/dx^2). dt: time step (s), finite and >= 0.
        backend: "compiled" or "reference".
    Every tensor input is differentiable.
    """
    op = "mpmtorch.p2g"
    _check_backend(op, backend)
    n, D = _check_positions(op, x)
    grid = GridSpec.checked(op, origin, dx, res, order, D)
    _check_tensor(op, "v", v, (n, D), x)
    _check_tensor(op, "C", C, (n, D, D), x)
    _check_tensor(op, "stress", stress, (n, D, D), x)
    _check_tensor(op, "mass", mass, (n,), x)
    _check_tensor(op, "vol", vol, (n,), x)
    args = (*grid.args(), check_dt(op, dt))
    if backend == "compiled":
        return _compiled("p2g", dict(x=x, v=v, C=C, stress=stress, mass=mass, vol=vol), args)
    return reference.p2g(x, v, C, stress, mass, vol, *args)


def g2p(grid_v, x, origin, dx, order: int = 2, *, backend: str = "compiled"):
    """Grid-to-particle gather: particle velocities [N, D] and APIC matrices C [N, D, D] from grid_v [*res, D].

    C = D^-1 sum_i w_ip v_i (x_i - x_p)^T, exact for affine velocity fields. Differentiable in grid_v and x.
    """
    op = "mpmtorch.g2p"
    _check_backend(op, backend)
    _, D = _check_positions(op, x)
    if not isinstance(grid_v, torch.Tensor) or grid_v.dim() != D + 1 or grid_v.shape[-1] != D:
        raise ValueError(f"{op}: grid_v must be a tensor of shape [*res, {D}] ({D} + 1 dimensions), got "
                         f"{list(grid_v.shape) if isinstance(grid_v, torch.Tensor) else type(grid_v).__name__}")
    grid = GridSpec.checked(op, origin, dx, list(grid_v.shape[:D]), order, D)
    _check_tensor(op, "grid_v", grid_v, grid_v.shape, x)
    args = (list(grid.origin), grid.dx, grid.order)
    if backend == "compiled":
        return _compiled("g2p", dict(grid_v=grid_v, x=x), args)
    return reference.g2p(grid_v, x, *args)


def p2g_mass(x, mass, origin, dx, res, order: int = 2, *, backend: str = "compiled"):
    """Mass-only particle-to-grid transfer: grid mass [*res]. Used by the grid-mass loss (often on a finer grid)."""
    op = "mpmtorch.p2g_mass"
    _check_backend(op, backend)
    n, D = _check_positions(op, x)
    grid = GridSpec.checked(op, origin, dx, res, order, D)
    _check_tensor(op, "mass", mass, (n,), x)
    if backend == "compiled":
        return _compiled("p2g_mass", dict(x=x, mass=mass), grid.args())
    return reference.p2g_mass(x, mass, *grid.args())


def _check_materials(op: str, F, mu, lam, material) -> None:
    n = F.shape[0]
    _check_tensor(op, "mu", mu, (n,), F)
    _check_tensor(op, "lam", lam, (n,), F)
    if not isinstance(material, torch.Tensor) or material.dtype != torch.int32:
        raise TypeError(f"{op}: material must be an int32 tensor of material ids")
    if tuple(material.shape) != (n,) or material.device != F.device or not material.is_contiguous():
        raise ValueError(f"{op}: material must be a contiguous [{n}] tensor on {F.device}")


def kirchhoff_stress(F, mu, lam, material, *, backend: str = "compiled"):
    """Kirchhoff stress tau = P F^T [N, D, D] of the built-in materials, D = 2 or 3 (from F.shape[1]).

    F: [N, D, D] deformation gradients (3D: closest rotation by polar decomposition, mpmtorch/rotation3.h). mu, lam: [N] Lame parameters (Pa). material: [N] int32 ids
    (0 fixed-corotated, 1 neo-Hookean, 2 weakly compressible fluid). Differentiable in F, mu and lam.
    Neo-Hookean particles with J = det F <= 0 raise UndefinedStressError (the energy is undefined there).
    """
    op = "mpmtorch.kirchhoff_stress"
    _check_backend(op, backend)
    if not isinstance(F, torch.Tensor) or F.dim() != 3 or tuple(F.shape[1:]) not in ((2, 2), (3, 3)):
        got = tuple(F.shape) if isinstance(F, torch.Tensor) else type(F).__name__
        raise ValueError(f"{op}: F must be a tensor of shape [N, 2, 2] or [N, 3, 3], got {got}")
    _check_tensor(op, "F", F, F.shape)
    _check_materials(op, F, mu, lam, material)
    if backend == "compiled":
        return _compiled("kirchhoff_stress", dict(F=F, mu=mu, lam=lam, material=material), ())
    return reference.kirchhoff_stress(F, mu, lam, material)


def substep(x, v, C, F, stress, mass, vol, origin, dx, res, order, dt, gravity, drag, mass_threshold, wall_kind,
            wall_band, clamp, tiles: int = 1, *, backend: str = "compiled"):
    """One fused MLS-MPM substep: P2G -> grid update -> G2P -> x' = x + dt v', F' = (I + dt C') F.

    Returns (x', v', C', F'). The backward recomputes the grid from the saved particle state. The scalar arguments
    are those of :class:`mpmtorch.ops.params.SubstepParams`; :func:`substep_with` takes that object instead.
    ``tiles`` = B: the grid holds B independent scenes back to back along axis 0 (res[0] / B nodes each): each
    scene's walls and clamp act at its own faces, and a particle whose stencil crosses a tile face is an
    OutOfGridError. Prefer :class:`mpmtorch.Simulator` (and :class:`mpmtorch.BatchedScenes` for batches), which
    validate a scene once and call this per step.
    """
    op = "mpmtorch.substep"
    _check_backend(op, backend)
    n, D = _check_positions(op, x)
    grid = GridSpec.checked(op, origin, dx, res, order, D)
    params = SubstepParams(grid, GridUpdate.checked(op, dt, gravity, drag, mass_threshold, wall_kind, wall_band, D),
                           bool(clamp), check_tiles(op, tiles, grid.res, grid.order))
    for name, t, shape in (("v", v, (n, D)), ("C", C, (n, D, D)), ("F", F, (n, D, D)),
                           ("stress", stress, (n, D, D)), ("mass", mass, (n,)), ("vol", vol, (n,))):
        _check_tensor(op, name, t, shape, x)
    return substep_with(x, v, C, F, stress, mass, vol, params, backend=backend)


def substep_with(x, v, C, F, stress, mass, vol, params: SubstepParams, *, backend: str = "compiled"):
    """:func:`substep` with its scalars as one checked :class:`SubstepParams`, for callers that validated the
    tensors already (the simulator, once per rollout): no per-call argument checks here beyond the kernels' own."""
    if backend == "compiled":
        return _compiled("substep", dict(x=x, v=v, C=C, F=F, stress=stress, mass=mass, vol=vol), params.args())
    return reference.substep(x, v, C, F, stress, mass, vol, *params.args())


def _checked_elastic_args(op, backend, x, v, C, F, mu, lam, material, mass, vol, origin, dx, res, order, dt, gravity,
                          drag, mass_threshold, wall_kind, wall_band, clamp, tiles) -> SubstepParams:
    """The argument checks of substep_elastic and rollout_elastic (the same inputs); their scalars as SubstepParams."""
    _check_backend(op, backend)
    n, D = _check_positions(op, x)
    grid = GridSpec.checked(op, origin, dx, res, order, D)
    params = SubstepParams(grid, GridUpdate.checked(op, dt, gravity, drag, mass_threshold, wall_kind, wall_band, D),
                           bool(clamp), check_tiles(op, tiles, grid.res, grid.order))
    for name, t, shape in (("v", v, (n, D)), ("C", C, (n, D, D)), ("F", F, (n, D, D)), ("mass", mass, (n,)),
                           ("vol", vol, (n,))):
        _check_tensor(op, name, t, shape, x)
    _check_materials(op, F, mu, lam, material)
    return params


def substep_elastic(x, v, C, F, mu, lam, material, mass, vol, origin, dx, res, order, dt, gravity, drag,
                    mass_threshold, wall_kind, wall_band, clamp, tiles: int = 1, *, backend: str = "compiled"):
    """:func:`substep` with the built-in materials' Kirchhoff stress of F (:func:`kirchhoff_stress`'s, from mu, lam
    and the int32 material ids [N]) in place of a stress tensor: ``substep(x, v, C, F, kirchhoff_stress(F, mu, lam,
    material), mass, vol, ...)`` as one op. The compiled CPU kernel evaluates the stress inside P2G and its VJP inside
    the P2G VJP, so a step is one op and one autograd node and its backward saves no stress (x, v, C, F only). The
    same numbers as the two ops (to the bit on the CPU). Differentiable in x, v, C, F, mu, lam, mass and vol.
    """
    params = _checked_elastic_args("mpmtorch.substep_elastic", backend, x, v, C, F, mu, lam, material, mass, vol,
                                   origin, dx, res, order, dt, gravity, drag, mass_threshold, wall_kind, wall_band,
                                   clamp, tiles)
    return substep_elastic_with(x, v, C, F, mu, lam, material, mass, vol, params, backend=backend)


def substep_elastic_with(x, v, C, F, mu, lam, material, mass, vol, params: SubstepParams, *,
                         backend: str = "compiled"):
    """:func:`substep_elastic` with its scalars as one checked :class:`SubstepParams` (see :func:`substep_with`)."""
    if backend == "compiled":
        return _compiled("substep_elastic", dict(x=x, v=v, C=C, F=F, mu=mu, lam=lam, material=material, mass=mass,
                                                 vol=vol), params.args())
    return reference.substep_elastic(x, v, C, F, mu, lam, material, mass, vol, *params.args())


def rollout_elastic(x, v, C, F, mu, lam, material, mass, vol, origin, dx, res, order, dt, gravity, drag,
                    mass_threshold, wall_kind, wall_band, clamp, tiles: int = 1, *, steps: int,
                    backend: str = "compiled"):
    """``steps`` :func:`substep_elastic` steps in one op: returns the state (x, v, C, F) after them. One op and one
    autograd node for all the steps (its backward runs the steps' backward ops in reverse from the trajectory it
    keeps: the same bytes per particle-step as the steps' nodes), so a rollout of small scenes no longer pays the
    Python, dispatcher and autograd cost of a step each step. The same bits as the steps one by one. Differentiable
    in x, v, C, F, mu, lam, mass and vol. :class:`mpmtorch.Simulator` uses it for the stretches of a rollout where
    nothing in Python acts between steps.
    """
    params = _checked_elastic_args("mpmtorch.rollout_elastic", backend, x, v, C, F, mu, lam, material, mass, vol,
                                   origin, dx, res, order, dt, gravity, drag, mass_threshold, wall_kind, wall_band,
                                   clamp, tiles)
    return rollout_elastic_with(x, v, C, F, mu, lam, material, mass, vol, params, steps, backend=backend)


def rollout_elastic_with(x, v, C, F, mu, lam, material, mass, vol, params: SubstepParams, steps: int, *,
                         backend: str = "compiled", typed_errors: bool = True):
    """:func:`rollout_elastic` with its scalars as one checked :class:`SubstepParams` (see :func:`substep_with`).
    Under a torch.func transform the steps run one by one (the multi-step op has no transform rules).
    ``typed_errors`` False: a failing step raises the op's ValueError (which names the step) instead of replaying
    the steps to raise that step's typed error, for a caller that replays them itself (the simulator)."""
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise ValueError(f"mpmtorch.rollout_elastic: steps must be an int >= 0, got {steps!r}")
    if backend != "compiled" or torch._C._functorch.maybe_current_level() is not None:
        for _ in range(steps):
            x, v, C, F = substep_elastic_with(x, v, C, F, mu, lam, material, mass, vol, params, backend=backend)
        return (x.clone(), v.clone(), C.clone(), F.clone()) if steps == 0 else (x, v, C, F)
    op = _OPS.get("rollout_elastic")
    if op is None:
        op = _OPS["rollout_elastic"] = torch.ops.mpmtorch.rollout_elastic.default
    try:
        return op(x, v, C, F, mu, lam, material, mass, vol, *params.args(), steps)
    except ValueError as exc:
        if not typed_errors:
            raise
        # The op names the step; its error is the step's op's: replay the steps one by one (the same bits) to raise
        # that step's typed error, with the step noted.
        xs, vs, Cs, Fs = (t.detach() for t in (x, v, C, F))
        with torch.no_grad():
            for k in range(steps):
                try:
                    xs, vs, Cs, Fs = substep_elastic_with(xs, vs, Cs, Fs, mu.detach(), lam.detach(), material,
                                                          mass.detach(), vol.detach(), params)
                except errors.OpError as step_exc:
                    step_exc.add_note(f"at step {k} of the {steps} steps of mpmtorch.rollout_elastic")
                    raise step_exc from exc
        raise

