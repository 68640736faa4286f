"""Pure-torch twins of every mpmtorch op, with the same signatures as ``torch.ops.mpmtorch.*``.

They are the test oracle and the ``backend="reference"`` path. Gradients come from torch autograd through these
expressions, never from the hand-written backward ops, so agreement between the two is a real check.

Symbols (Hu et al. 2018): ``x`` positions [N, D], ``v`` velocities [N, D], ``C`` APIC affine velocities [N, D, D],
``stress`` Kirchhoff stress tau = P F^T [N, D, D], ``mass`` [N], ``vol`` [N], grid ``origin`` [D] and ``dx`` in
world units, ``res`` nodes per axis, ``order`` 2 (quadratic) or 3 (cubic) B-spline, ``dt`` seconds.
A node i sits at origin + i dx; grids are [*res] (mass) and [*res, D] (momentum, velocity).

Checks under torch.compile: in eager mode a failed check (a particle outside the grid, an undefined stress) reads
its mask on the host and raises the typed OpError naming the first failing particle, as the kernels do. Inside a
region torch.compile traces (``torch.compiler.is_compiling()``), the same condition is a ``torch._assert_async``
op instead: no host read and no graph break, so a reference step compiles with ``fullgraph=True``; a failure then
raises a RuntimeError naming the op and the check (not the particle; rerun eagerly for that).
"""

from __future__ import annotations

import itertools
from typing import Sequence

import torch

from . import errors, rotation
from .stencil import margins, width

__all__ = [
    "substep_elastic",
    "rollout_elastic",
    "bspline_weights",
    "p2g",
    "g2p",
    "p2g_mass",
    "kirchhoff_stress",
    "substep",
    "grid_update",
]


def bspline_weights(f: torch.Tensor, order: int) -> torch.Tensor:
    """1D B-spline weights of the ``width(order)`` stencil nodes for fractional coordinates ``f`` [...]: [..., W]."""
    if order == 2:
        a, b, c = 1.5 - f, f - 1.0, f - 0.5
        return torch.stack([0.5 * a * a, 0.75 - b * b, 0.5 * c * c], dim=-1)
    if order == 3:
        u0, d1, u3 = 2.0 - f, f - 1.0, f - 1.0
        return torch.stack(
            [
                u0**3 / 6.0,
                0.5 * d1**3 - d1**2 + 2.0 / 3.0,
                0.5 * u0**3 - u0**2 + 2.0 / 3.0,
                u3**3 / 6.0,
            ],
            dim=-1,
        )
    raise ValueError(f"bspline_weights: order must be 2 or 3, got {order}")


def _inertia_inv(order: int, dx: float) -> float:
    return (4.0 if order == 2 else 3.0) / (dx * dx)


def _failed(op: str, bad: torch.Tensor, what: str) -> bool:
    """Whether check ``bad`` (a [N] mask) failed, read on the host in eager mode. While torch.compile traces, the
    check is an assert op instead (no host read, no graph break) and this returns False."""
    if torch.compiler.is_compiling():
        torch._assert_async(~bad.any(), f"{op}: {what} (a check of the reference twin; run eagerly to name the "
                                        f"particle)")
        return False
    return bool(bad.any())


def _check_inside(op: str, x: torch.Tensor, origin: Sequence[float], dx: float, res: Sequence[int], order: int,
                  tiles: int = 1):
    lo_m, hi_m = margins(order)
    xi = (x - torch.as_tensor(origin, dtype=x.dtype, device=x.device)) / dx
    hi = torch.as_tensor([r - hi_m for r in res], dtype=x.dtype, device=x.device)
    bad = ~((xi >= lo_m) & (xi < hi)).all(dim=1)
    if tiles > 1:
        # Tiled scenes: the stencil along axis 0 must also lie inside one tile (the kernels' base-node rule).
        rows = res[0] // tiles
        base = torch.floor(xi[:, 0].detach() - 0.5) if order == 2 else torch.floor(xi[:, 0].detach()) - 1.0
        bad = bad | (torch.remainder(base, rows) > rows - width(order))
    if _failed(op, bad, "a particle's B-spline stencil is outside the grid (or its tile) or its position is not "
                        "finite"):
        p = errors.first_index(bad)
        kind = "out_of_grid" if bool(torch.isfinite(x[p]).all()) else "non_finite_input"
        raise errors.from_status(op, kind, "x", p, x)
    return xi


class _Stencil:
    """Flat node indices [N, S], weights [N, S] and offsets x_i - x_p [N, S, D] of every particle's stencil."""

    def __init__(self, op, x, origin, dx, res, order):
        D = x.shape[1]
        W = width(order)
        xi = _check_inside(op, x, origin, dx, res, order)
        shift = 0.5 if order == 2 else 0.0
        extra = 0 if order == 2 else -1
        # The base index is piecewise constant in x: detach so autograd sees only f's dependence, like the kernels.
        base = (torch.floor(xi.detach() - shift)).to(torch.int64) + extra  # [N, D]
        f = xi - base.to(x.dtype)  # [N, D]
        w1 = bspline_weights(f, order)  # [N, D, W]
        offsets = torch.tensor(list(itertools.product(range(W), repeat=D)), device=x.device)  # [S, D]
        node = base[:, None, :] + offsets[None]  # [N, S, D]
        strides = [1] * D
        for a in range(D - 2, -1, -1):
            strides[a] = strides[a + 1] * res[a + 1]
        self.flat = (node * torch.tensor(strides, device=x.device)).sum(-1)  # [N, S]
        w = torch.ones_like(self.flat, dtype=x.dtype)
        for a in range(D):
            w = w * w1[:, a, :][:, offsets[:, a]]
        self.w = w  # [N, S]
        self.dpos = (offsets[None].to(x.dtype) - f[:, None, :]) * dx  # [N, S, D]


def _connected(out: torch.Tensor, *inputs: torch.Tensor) -> torch.Tensor:
    """``out`` (zeros for empty input) with a zero-valued dependence on ``inputs``, so backward gives zero grads."""
    for t in inputs:
        out = out + 0.0 * t.sum()
    return out


def p2g(x, v, C, stress, mass, vol, origin, dx, res, order, dt):
    """Particles -> grid mass [*res] and momentum [*res, D], stress folded into the affine momentum."""
    n, D = x.shape
    num_nodes = 1
    for r in res:
        num_nodes *= r
    grid_mass = x.new_zeros(num_nodes)
    grid_mom = x.new_zeros(num_nodes, D)
    if n == 0:
        return (_connected(grid_mass.reshape(*res), x, v, C, stress, mass, vol),
                _connected(grid_mom.reshape(*res, D), x, v, C, stress, mass, vol))
    s = _Stencil("mpmtorch.reference.p2g", x, origin, dx, res, order)
    A = mass[:, None, None] * C - (dt * _inertia_inv(order, dx)) * vol[:, None, None] * stress  # [N, D, D]
    contrib = mass[:, None, None] * v[:, None, :] + torch.einsum("nab,nsb->nsa", A, s.dpos)  # [N, S, D]
    flat = s.flat.reshape(-1)
    grid_mass = grid_mass.index_add(0, flat, (s.w * mass[:, None]).reshape(-1))
    grid_mom = grid_mom.index_add(0, flat, (s.w[..., None] * contrib).reshape(-1, D))
    return grid_mass.reshape(*res), grid_mom.reshape(*res, D)


def g2p(grid_v, x, origin, dx, order):
    """Grid velocity [*res, D] -> particle velocity [N, D] and APIC matrix C [N, D, D]."""
    n, D = x.shape
    res = list(grid_v.shape[:D])
    if n == 0:
        return _connected(x.new_zeros(0, D), grid_v, x), _connected(x.new_zeros(0, D, D), grid_v, x)
    s = _Stencil("mpmtorch.reference.g2p", x, origin, dx, res, order)
    vi = grid_v.reshape(-1, D)[s.flat]  # [N, S, D]
    v = (s.w[..., None] * vi).sum(1)
    C = _inertia_inv(order, dx) * torch.einsum("ns,nsa,nsb->nab", s.w, vi, s.dpos)
    return v, C


def p2g_mass(x, mass, origin, dx, res, order):
    """Particles -> grid mass [*res] only."""
    n, D = x.shape
    num_nodes = 1
    for r in res:
        num_nodes *= r
    grid_mass = x.new_zeros(num_nodes)
    if n == 0:
        return _connected(grid_mass.reshape(*res), x, mass)
    s = _Stencil("mpmtorch.reference.p2g_mass", x, origin, dx, res, order)
    grid_mass = grid_mass.index_add(0, s.flat.reshape(-1), (s.w * mass[:, None]).reshape(-1))
    return grid_mass.reshape(*res)


def _kirchhoff_stress_3d(F, mu, lam, material):
    """3D twin, with the compiled op's errors: the first invalid id or undefined (neo-Hookean J <= 0) particle."""
    if F.shape[0] == 0:
        return _connected(torch.zeros_like(F), F, mu, lam)
    invalid = (material < 0) | (material > 2)
    undefined = (material == 1) & ~(rotation._det(F) > 0)
    if _failed("mpmtorch.reference.kirchhoff_stress", invalid | undefined,
               "an invalid material id, or a neo-Hookean particle with J = det F <= 0"):
        p = errors.first_index(invalid | undefined)
        if bool(invalid[p]):
            raise errors.from_status("mpmtorch.reference.kirchhoff_stress", "invalid_material", "material", p,
                                     material)
        raise errors.from_status("mpmtorch.reference.kirchhoff_stress", "undefined_stress", "F", p, F)
    return rotation.kirchhoff_stress_3d(F, mu, lam, material)


_ROTATION_EPS = {torch.float32: 1e-6, torch.float64: 1e-12}


def kirchhoff_stress(F, mu, lam, material):
    """Kirchhoff stress tau [N, D, D] of the built-in materials (ids as in mpmtorch.materials), D = F.shape[1];
    3D is mpmtorch.ops.rotation.kirchhoff_stress_3d (the polar decomposition with the safe derivative)."""
    if F.shape[1] == 3:
        return _kirchhoff_stress_3d(F, mu, lam, material)
    if F.shape[0] == 0:
        return _connected(torch.zeros_like(F), F, mu, lam)
    J = F[:, 0, 0] * F[:, 1, 1] - F[:, 0, 1] * F[:, 1, 0]
    eye = torch.eye(2, dtype=F.dtype, device=F.device).expand_as(F)
    # fixed-corotated
    a = F[:, 0, 0] + F[:, 1, 1]
    b = F[:, 1, 0] - F[:, 0, 1]
    eps = _ROTATION_EPS[F.dtype]
    r2 = a * a + b * b
    ok = r2 > eps * eps
    # sqrt is only differentiated where it is used: at r = 0 its backward would put 0 * inf = NaN into grad_F.
    r_safe = torch.sqrt(torch.where(ok, r2, torch.ones_like(r2)))
    c = torch.where(ok, a / r_safe, torch.ones_like(a))
    s = torch.where(ok, b / r_safe, torch.zeros_like(b))
    R = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)
    cof = torch.stack(
        [torch.stack([F[:, 1, 1], -F[:, 1, 0]], -1), torch.stack([-F[:, 0, 1], F[:, 0, 0]], -1)], -2
    )
    P = 2.0 * mu[:, None, None] * (F - R) + (lam * (J - 1.0))[:, None, None] * cof
    tau_fc = P @ F.transpose(1, 2)
    # neo-Hookean
    invalid = (material < 0) | (material > 2)
    undefined = (material == 1) & ~(J > 0)
    if _failed("mpmtorch.reference.kirchhoff_stress", invalid | undefined,
               "an invalid material id, or a neo-Hookean particle with J = det F <= 0"):
        # The first failing particle, as the kernels report it (an invalid id and an undefined stress alike).
        p = errors.first_index(invalid | undefined)
        if bool(invalid[p]):
            raise errors.from_status("mpmtorch.reference.kirchhoff_stress", "invalid_material", "material", p,
                                     material)
        raise errors.from_status("mpmtorch.reference.kirchhoff_stress", "undefined_stress", "F", p, F)
    J_safe = torch.where(J > 0, J, torch.ones_like(J))
    tau_nh = mu[:, None, None] * (F @ F.transpose(1, 2) - eye) + (lam * torch.log(J_safe))[:, None, None] * eye
    # weakly compressible fluid
    tau_fl = ((lam + mu) * J * (J - 1.0))[:, None, None] * eye
    m = material[:, None, None]
    return torch.where(m == 0, tau_fc, torch.where(m == 1, tau_nh, tau_fl))


def grid_update(grid_mass, grid_mom, dt, gravity, drag, mass_threshold, wall_kind, wall_band, tiles: int = 1):
    """Grid momentum -> velocity [*res, D]: division by mass above the threshold, gravity, drag, walls (with
    ``tiles`` scenes along axis 0, each scene's walls at its own faces)."""
    D = grid_mom.shape[-1]
    res = grid_mass.shape
    active = grid_mass > mass_threshold
    safe_mass = torch.where(active, grid_mass, torch.ones_like(grid_mass))
    g = torch.as_tensor(gravity, dtype=grid_mom.dtype, device=grid_mom.device)
    u = (grid_mom / safe_mass[..., None] + dt * g) * (1.0 - dt * drag)
    u = torch.where(active[..., None], u, torch.zeros_like(u))
    keep = torch.ones_like(u, dtype=torch.bool)
    for a in range(D):
        idx = torch.arange(res[a], device=u.device).reshape([-1 if k == a else 1 for k in range(D)])
        r = res[a]
        if a == 0 and tiles > 1:
            r = res[0] // tiles
            idx = idx % r  # the row inside the node's own scene
        for side in range(2):
            kind = int(wall_kind[2 * a + side])
            band = int(wall_band[2 * a + side])
            if kind == 0:
                continue
            in_band = (idx < band) if side == 0 else (idx >= r - band)
            in_band = in_band.expand(res)
            if kind == 2:
                keep = keep & ~in_band[..., None]
            else:
                into = (u[..., a] < 0) if side == 0 else (u[..., a] > 0)
                comp = torch.zeros_like(keep)
                comp[..., a] = in_band & into
                keep = keep & ~comp
    return torch.where(keep, u, torch.zeros_like(u))


def substep(x, v, C, F, stress, mass, vol, origin, dx, res, order, dt, gravity, drag, mass_threshold, wall_kind,
            wall_band, clamp, tiles=1):
    """One MLS-MPM substep: P2G -> grid update -> G2P -> x' = x + dt v', F' = (I + dt C') F. ``tiles`` > 1: that
    many independent scenes back to back along axis 0, walls and clamp at each scene's own faces."""
    if x.shape[0] == 0:
        return tuple(_connected(t.clone(), x, v, C, F, stress, mass, vol) for t in (x, v, C, F))
    _check_inside("mpmtorch.reference.substep", x, origin, dx, res, order, tiles)
    grid_mass, grid_mom = p2g(x, v, C, stress, mass, vol, origin, dx, res, order, dt)
    grid_v = grid_update(grid_mass, grid_mom, dt, gravity, drag, mass_threshold, wall_kind, wall_band, tiles)
    v_new, C_new = g2p(grid_v, x, origin, dx, order)
    x_new = x + dt * v_new
    if clamp:
        lo_m, hi_m = margins(order)
        slack = 1e-3
        res_box = [res[0] // tiles, *res[1:]]
        lo = torch.as_tensor([o + (lo_m + slack) * dx for o in origin], dtype=x.dtype, device=x.device)
        hi = torch.as_tensor(
            [o + (r - hi_m - slack) * dx for o, r in zip(origin, res_box)], dtype=x.dtype, device=x.device
        )
        if tiles > 1:
            # Each particle's box is its own tile's (the tile of its position at the start of the step).
            width0 = res_box[0] * dx
            shift = torch.floor((x[:, 0].detach() - origin[0]) / width0) * width0
            lo = lo + torch.nn.functional.pad(shift[:, None], (0, x.shape[1] - 1))
            hi = hi + torch.nn.functional.pad(shift[:, None], (0, x.shape[1] - 1))
        x_new = torch.maximum(torch.minimum(x_new, hi), lo)
    eye = torch.eye(x.shape[1], dtype=x.dtype, device=x.device)
    F_new = (eye + dt * C_new) @ F
    return x_new, v_new, C_new, F_new


def substep_elastic(x, v, C, F, mu, lam, material, mass, vol, origin, dx, res, order, dt, gravity, drag,
                    mass_threshold, wall_kind, wall_band, clamp, tiles=1):
    """:func:`substep` with the built-in materials' stress of F (:func:`kirchhoff_stress`), the twin of the fused
    compiled op."""
    return substep(x, v, C, F, kirchhoff_stress(F, mu, lam, material), mass, vol, origin, dx, res, order, dt, gravity,
                   drag, mass_threshold, wall_kind, wall_band, clamp, tiles)


def rollout_elastic(x, v, C, F, mu, lam, material, mass, vol, origin, dx, res, order, dt, gravity, drag,
                    mass_threshold, wall_kind, wall_band, clamp, tiles=1, steps=1):
    """``steps`` :func:`substep_elastic` steps, the twin of the compiled multi-step op (its outputs never alias its
    inputs, also for steps = 0)."""
    if steps == 0:
        return x.clone(), v.clone(), C.clone(), F.clone()
    for _ in range(steps):
        x, v, C, F = substep_elastic(x, v, C, F, mu, lam, material, mass, vol, origin, dx, res, order, dt, gravity,
                                     drag, mass_threshold, wall_kind, wall_band, clamp, tiles)
    return x, v, C, F
