"""Public transfer and material ops: input validation, fake kernels, autograd, and backend selection.

Each op exists as ``torch.ops.mpmtorch.<name>`` (compiled kernels, hand-written backward registered here as its own
op, so opcheck and torch.compile see it) and as a pure-torch twin in :mod:`mpmtorch.reference` with the same signature. The functions below validate their
inputs, name the op and the argument in every error, and dispatch on ``backend``: ``"compiled"`` (default) or
``"reference"``. The compiled path goes through small ``torch.autograd.Function`` classes (end of this file) that call
the same forward and backward ops with less per-call Python than the generic ``torch.library`` autograd wrapper;
tests check both paths give identical bits.

Shapes (N particles, D = 2 dimensions, a grid of ``res`` nodes per axis):
  x [N, D] positions (world units), v [N, D] velocities (units/s), C [N, D, D] APIC affine velocity (1/s),
  stress [N, D, D] Kirchhoff stress tau = P F^T (pressure units times volume ratio), mass [N], vol [N] (area in 2D),
  grid mass [*res], grid momentum / velocity [*res, D]. origin [D] and dx are world units, dt seconds.

Devices: every op has a CPU and (when built with CUDA) a CUDA kernel. The CPU kernels are deterministic. On CUDA the
scatters (p2g, p2g_mass, the grid gradient in g2p_backward, substep and substep_backward) add with atomics, so
their float32 and float64 results are not bit-reproducible from run to run; compare them with tolerances.

Particles outside the grid: every op raises ``ValueError`` naming the first particle whose B-spline stencil leaves
the grid; it never clamps silently and never writes out of bounds. With the quadratic spline a particle must satisfy
0.5 <= (x - origin) / dx < res - 1.5 on every axis; with the cubic 1 <= ... < res - 2. The simulator offers clamping.
"""

from __future__ import annotations

from typing import Sequence

import torch

from . import extension as _extension
from . import reference
from .stencil import SPLINE_ORDERS

__all__ = ["p2g", "g2p", "p2g_mass", "kirchhoff_stress", "substep", "BACKENDS"]

BACKENDS = ("compiled", "reference")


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


def _check_positions(op: str, x) -> int:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{op}: x must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() != 2 or x.shape[1] != 2:
        raise ValueError(f"{op}: x must have shape [N, 2] (only 2D is built), got {list(x.shape)}")
    _check_tensor(op, "x", x, x.shape)
    return x.shape[0]


def _check_grid_args(op: str, origin, dx, res, order, D: int = 2) -> tuple[list[float], float, list[int], int]:
    if isinstance(order, bool) or not isinstance(order, int) or order not in SPLINE_ORDERS:
        raise ValueError(f"{op}: order must be 2 (quadratic) or 3 (cubic B-spline), got {order!r}")
    try:
        origin = [float(o) for o in origin]
    except (TypeError, ValueError):
        raise TypeError(f"{op}: origin must be a sequence of {D} numbers, got {origin!r}") from None
    if len(origin) != D:
        raise ValueError(f"{op}: origin must have {D} entries, got {len(origin)}")
    if not isinstance(dx, (int, float)) or not dx > 0 or dx != dx or dx == float("inf"):
        raise ValueError(f"{op}: dx must be a positive finite number, got {dx!r}")
    if res is not None:
        res = [int(r) for r in res]
        if len(res) != D:
            raise ValueError(f"{op}: res must have {D} entries, got {len(res)}")
        if any(r < order + 1 for r in res):
            raise ValueError(f"{op}: every res entry must be at least {order + 1} (the stencil width), got {res}")
    if order not in SPLINE_ORDERS:
        raise ValueError(f"{op}: order must be 2 (quadratic) or 3 (cubic B-spline), got {order!r}")
    return origin, float(dx), res, int(order)


def _check_grid_update_args(op, dt, gravity, drag, mass_threshold, wall_kind, wall_band, D: int = 2) -> None:
    def numbers(name, seq, count):
        try:
            vals = [float(g) for g in seq]
        except (TypeError, ValueError):
            raise TypeError(f"{op}: {name} must be a sequence of {count} numbers, got {seq!r}") from None
        if len(vals) != count:
            raise ValueError(f"{op}: {name} must have {count} entries, got {len(vals)}")
        return vals

    if not isinstance(dt, (int, float)) or not (dt >= 0) or dt == float("inf"):
        raise ValueError(f"{op}: dt must be a finite number >= 0, got {dt!r}")
    if any(g != g or abs(g) == float("inf") for g in numbers("gravity", gravity, D)):
        raise ValueError(f"{op}: gravity must be finite, got {list(gravity)}")
    if not isinstance(drag, (int, float)) or not (0 <= dt * drag < 1):
        raise ValueError(f"{op}: drag must satisfy 0 <= dt * drag < 1, got drag {drag!r} with dt {dt!r}")
    if not isinstance(mass_threshold, (int, float)) or not (mass_threshold >= 0):
        raise ValueError(f"{op}: mass_threshold must be a number >= 0, got {mass_threshold!r}")
    kinds = numbers("wall_kind", wall_kind, 2 * D)
    if any(k not in (0.0, 1.0, 2.0) for k in kinds):
        raise ValueError(f"{op}: wall_kind entries must be 0 (none), 1 (slip) or 2 (sticky), got {list(wall_kind)}")
    bands = numbers("wall_band", wall_band, 2 * D)
    if any(b < 0 or b != int(b) for b in bands):
        raise ValueError(f"{op}: wall_band entries must be >= 0 (whole nodes), got {list(wall_band)}")


# --------------------------------------------------------------------------------------------------- fake kernels


def _same_device(op: str, **tensors) -> None:
    """Fake kernels run whenever any input is a meta/fake tensor: refuse mixes, as the real kernels do."""
    (first, t0), *rest = tensors.items()
    for name, t in rest:
        if t.device != t0.device:
            raise ValueError(f"mpmtorch.{op}: {name} must be on {t0.device} (the device of {first}), got {t.device}")


def _register_fakes() -> None:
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


# --------------------------------------------------------------------------------------------------- autograd
#
# One autograd.Function per op holds the backward: what it saves and how it calls the hand-written backward op.
# The public wrappers call these Functions (less per-call Python than the generic torch.library wrapper); the same
# save/grads code is registered with torch.library.register_autograd for direct torch.ops.mpmtorch.* calls, so
# opcheck and torch.compile see the ops. Tests check that both paths give identical bits.


def _zeros_if_none(grads, like):
    return [torch.zeros_like(t) if g is None else g for g, t in zip(grads, like)]


class _OpFunction(torch.autograd.Function):
    """Base: subclasses name ``op`` and ``n_tensors`` (leading tensor inputs), and define ``save`` and ``grads``.
    ``forward(ctx, *tensors, args)`` takes the op's non-tensor arguments as one tuple."""

    op: str
    n_tensors: int

    @classmethod
    def forward(cls, ctx, *inputs):
        *tensors, args = inputs
        with torch._C._AutoDispatchBelowAutograd():
            out = getattr(torch.ops.mpmtorch, cls.op)(*tensors, *args)
        cls.save(ctx, tensors, tuple(args), out)
        return out

    @classmethod
    def backward(cls, ctx, *grad_outputs):
        return (*cls.grads(ctx, *grad_outputs), None)

    @classmethod
    def register(cls) -> None:
        n = cls.n_tensors

        def setup(ctx, inputs, output):
            cls.save(ctx, inputs[:n], tuple(inputs[n:]), output)

        def backward(ctx, *grad_outputs):
            return (*cls.grads(ctx, *grad_outputs), *([None] * len(ctx.args)))

        torch.library.register_autograd(f"mpmtorch::{cls.op}", backward, setup_context=setup)


class P2GFunction(_OpFunction):
    op, n_tensors = "p2g", 6

    @staticmethod
    def save(ctx, tensors, args, out):
        ctx.save_for_backward(*tensors)  # x, v, C, stress, mass, vol
        ctx.args = args  # origin, dx, res, order, dt

    @staticmethod
    def grads(ctx, grad_mass, grad_mom):
        x = ctx.saved_tensors[0]
        res = list(ctx.args[2])
        if grad_mass is None:
            grad_mass = x.new_zeros(res)
        if grad_mom is None:
            grad_mom = x.new_zeros(res + [x.shape[1]])
        return torch.ops.mpmtorch.p2g_backward(grad_mass.contiguous(), grad_mom.contiguous(), *ctx.saved_tensors,
                                               *ctx.args)


class G2PFunction(_OpFunction):
    op, n_tensors = "g2p", 2

    @staticmethod
    def save(ctx, tensors, args, out):
        ctx.save_for_backward(*tensors)  # grid_v, x
        ctx.args = args  # origin, dx, order

    @staticmethod
    def grads(ctx, grad_v, grad_C):
        grid_v, x = ctx.saved_tensors
        n, D = x.shape
        grad_v, grad_C = _zeros_if_none([grad_v, grad_C], [x, x.new_empty(n, D, D)])
        return torch.ops.mpmtorch.g2p_backward(grad_v.contiguous(), grad_C.contiguous(), grid_v, x, *ctx.args)


class P2GMassFunction(_OpFunction):
    op, n_tensors = "p2g_mass", 2

    @staticmethod
    def save(ctx, tensors, args, out):
        ctx.save_for_backward(*tensors)  # x, mass
        ctx.args = args  # origin, dx, res, order

    @staticmethod
    def grads(ctx, grad_grid_mass):
        return torch.ops.mpmtorch.p2g_mass_backward(grad_grid_mass.contiguous(), *ctx.saved_tensors, *ctx.args)


class StressFunction(_OpFunction):
    op, n_tensors = "kirchhoff_stress", 4

    @staticmethod
    def save(ctx, tensors, args, out):
        ctx.save_for_backward(*tensors)  # F, mu, lam, material
        ctx.args = args  # none

    @staticmethod
    def grads(ctx, grad_tau):
        F, mu, lam, material = ctx.saved_tensors
        return (*torch.ops.mpmtorch.kirchhoff_stress_backward(grad_tau.contiguous(), F, mu, lam, material), None)


class SubstepFunction(_OpFunction):
    """The fused substep; its backward recomputes the grid from the saved particle state."""

    op, n_tensors = "substep", 7

    @staticmethod
    def save(ctx, tensors, args, out):
        # v_new and C_new are the next step's inputs in a rollout, so saving them costs no memory.
        ctx.save_for_backward(*tensors, out[1], out[2])  # x, v, C, F, stress, mass, vol, v_new, C_new
        ctx.args = args

    @staticmethod
    def grads(ctx, gx, gv, gC, gF):
        x, v, C, F, stress, mass, vol, v_new, C_new = ctx.saved_tensors
        gx, gv, gC, gF = _zeros_if_none([gx, gv, gC, gF], [x, v, C, F])
        return torch.ops.mpmtorch.substep_backward(gx.contiguous(), gv.contiguous(), gC.contiguous(), gF.contiguous(),
                                                   v_new, C_new, x, v, C, F, stress, mass, vol, *ctx.args)


def _register_autograd() -> None:
    for fn in (P2GFunction, G2PFunction, P2GMassFunction, StressFunction, SubstepFunction):
        fn.register()


def register() -> None:
    """Register fake kernels and autograd for the compiled ops (called once by mpmtorch/__init__)."""
    _register_fakes()
    _register_autograd()


# --------------------------------------------------------------------------------------------------- public API


def p2g(x, v, C, stress, mass, vol, origin, dx, res, order: int = 2, dt: float = 0.0, *, backend: str = "compiled"):
    """Particle-to-grid transfer (MLS-MPM): grid mass [*res] and momentum [*res, 2].

    Args:
        x: [N, 2] positions. v: [N, 2] velocities. C: [N, 2, 2] APIC affine velocities.
        stress: [N, 2, 2] Kirchhoff stress tau; folded in as A = m C - dt vol D^-1 tau.
        mass: [N] masses. vol: [N] volumes (areas). origin: 2 floats. dx: node spacing. res: 2 ints.
        order: 2 (quadratic, D^-1 = 4/dx^2) or 3 (cubic, D^-1 = 3/dx^2). dt: time step (s).
        backend: "compiled" or "reference".
    Every tensor input is differentiable.
    """
    op = "mpmtorch.p2g"
    _check_backend(op, backend)
    n = _check_positions(op, x)
    origin, dx, res, order = _check_grid_args(op, origin, dx, res, order)
    _check_tensor(op, "v", v, (n, 2), x)
    _check_tensor(op, "C", C, (n, 2, 2), x)
    _check_tensor(op, "stress", stress, (n, 2, 2), x)
    _check_tensor(op, "mass", mass, (n,), x)
    _check_tensor(op, "vol", vol, (n,), x)
    if backend == "compiled":
        return P2GFunction.apply(x, v, C, stress, mass, vol, (origin, dx, res, order, float(dt)))
    return reference.p2g(x, v, C, stress, mass, vol, origin, dx, res, order, float(dt))


def g2p(grid_v, x, origin, dx, order: int = 2, *, backend: str = "compiled"):
    """Grid-to-particle gather: particle velocities [N, 2] and APIC matrices C [N, 2, 2] from grid_v [*res, 2].

    C = D^-1 sum_i w_ip v_i (x_i - x_p)^T, exact for affine velocity fields. Differentiable in grid_v and x.
    """
    op = "mpmtorch.g2p"
    _check_backend(op, backend)
    _check_positions(op, x)
    if not isinstance(grid_v, torch.Tensor) or grid_v.dim() != 3 or grid_v.shape[-1] != 2:
        raise ValueError(f"{op}: grid_v must be a tensor of shape [res0, res1, 2], got "
                         f"{list(grid_v.shape) if isinstance(grid_v, torch.Tensor) else type(grid_v).__name__}")
    origin, dx, _, order = _check_grid_args(op, origin, dx, list(grid_v.shape[:2]), order)
    _check_tensor(op, "grid_v", grid_v, grid_v.shape, x)
    if backend == "compiled":
        return G2PFunction.apply(grid_v, x, (origin, dx, order))
    return reference.g2p(grid_v, x, origin, dx, order)


def p2g_mass(x, mass, origin, dx, res, order: int = 2, *, backend: str = "compiled"):
    """Mass-only particle-to-grid transfer: grid mass [*res]. Used by the grid-mass loss (often on a finer grid)."""
    op = "mpmtorch.p2g_mass"
    _check_backend(op, backend)
    n = _check_positions(op, x)
    origin, dx, res, order = _check_grid_args(op, origin, dx, res, order)
    _check_tensor(op, "mass", mass, (n,), x)
    if backend == "compiled":
        return P2GMassFunction.apply(x, mass, (origin, dx, res, order))
    return reference.p2g_mass(x, mass, origin, dx, res, order)


def kirchhoff_stress(F, mu, lam, material, *, backend: str = "compiled"):
    """Kirchhoff stress tau = P F^T [N, 2, 2] of the built-in materials.

    F: [N, 2, 2] deformation gradients. mu, lam: [N] Lame parameters (Pa). material: [N] int32 ids
    (0 fixed-corotated, 1 neo-Hookean, 2 weakly compressible fluid). Differentiable in F, mu and lam.
    Neo-Hookean particles with J = det F <= 0 raise ValueError (the energy is undefined there).
    """
    op = "mpmtorch.kirchhoff_stress"
    _check_backend(op, backend)
    if not isinstance(F, torch.Tensor) or F.dim() != 3 or tuple(F.shape[1:]) != (2, 2):
        raise ValueError(f"{op}: F must be a tensor of shape [N, 2, 2]")
    _check_tensor(op, "F", F, F.shape)
    n = F.shape[0]
    _check_tensor(op, "mu", mu, (n,), F)
    _check_tensor(op, "lam", lam, (n,), F)
    if not isinstance(material, torch.Tensor) or material.dtype != torch.int32:
        raise TypeError(f"{op}: material must be an int32 tensor of material ids")
    if tuple(material.shape) != (n,) or material.device != F.device or not material.is_contiguous():
        raise ValueError(f"{op}: material must be a contiguous [{n}] tensor on {F.device}")
    if backend == "compiled":
        return StressFunction.apply(F, mu, lam, material, ())
    return reference.kirchhoff_stress(F, mu, lam, material)


def substep(x, v, C, F, stress, mass, vol, origin, dx, res, order, dt, gravity, drag, mass_threshold, wall_kind,
            wall_band, clamp, *, backend: str = "compiled"):
    """One fused MLS-MPM substep: P2G -> grid update -> G2P -> x' = x + dt v', F' = (I + dt C') F.

    Returns (x', v', C', F'). The backward recomputes the grid from the saved particle state. Prefer
    :class:`mpmtorch.Simulator`, which validates a scene once and calls this per step.
    """
    op = "mpmtorch.substep"
    _check_backend(op, backend)
    n = _check_positions(op, x)
    origin, dx, res, order = _check_grid_args(op, origin, dx, res, order)
    for name, t, shape in (("v", v, (n, 2)), ("C", C, (n, 2, 2)), ("F", F, (n, 2, 2)),
                           ("stress", stress, (n, 2, 2)), ("mass", mass, (n,)), ("vol", vol, (n,))):
        _check_tensor(op, name, t, shape, x)
    _check_grid_update_args(op, dt, gravity, drag, mass_threshold, wall_kind, wall_band)
    args = (origin, dx, res, order, float(dt), [float(g) for g in gravity], float(drag), float(mass_threshold),
            [int(k) for k in wall_kind], [int(b) for b in wall_band], bool(clamp))
    if backend == "compiled":
        return SubstepFunction.apply(x, v, C, F, stress, mass, vol, args)
    return reference.substep(x, v, C, F, stress, mass, vol, *args)

