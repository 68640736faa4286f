"""Materials: which stress a particle feels and what plastic state it carries (see :class:`Material` for the hooks a
material declares; a new material is one subclass in one file, e.g. materials_stvk.py).

Built-in materials run in the compiled ``kirchhoff_stress`` op (hand-written backward); ``TorchStress`` wraps any
differentiable callable or ``nn.Module`` (gradients reach its parameters). Per-particle Young's modulus E and Poisson
ratio nu live on :class:`mpmtorch.particles.Particles`, so they can be optimized; the material objects carry the
model and its non-elastic parameters.

Kernel ids (csrc/include/mpmtorch/material.h): 0 fixed-corotated, 1 neo-Hookean, 2 weakly compressible fluid.
"""

from __future__ import annotations

from typing import Callable, Optional

import torch
from torch import nn

KERNEL_FIXED_COROTATED = 0
KERNEL_NEO_HOOKEAN = 1
KERNEL_FLUID = 2


def lame_parameters(E: torch.Tensor, nu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(mu, lam) from Young's modulus and Poisson ratio (differentiable). nu must lie in (-1, 0.5)."""
    mu = E / (2.0 * (1.0 + nu))
    lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    return mu, lam


class Material(nn.Module):
    """A material: its stress and, optionally, what it does around the substep. The simulator groups particles by
    material and calls, for each group that has particles, only the hooks its material declares (overrides):

    ``kernel_id``         the compiled stress model (see the module docstring), or None: ``stress`` in torch.
    ``stress(F, mu, lam)``  the Kirchhoff stress tau [n, 2, 2] of F [n, 2, 2], mu, lam [n] (torch materials).
    ``plastic_state``     names of the per-particle plastic state it carries (in ``State.plastic``, [N] over all
                          particles, initialized by ``initial_plastic``); () for elastic materials: nothing stored.
    ``harden(mu, lam, plastic)``  the Lame parameters [n] its stress uses, scaled by its plastic state (before the
                          stress; ``plastic``: name -> [n] of the group).
    ``project(F, plastic)``  the plastic projection after the substep: (F [n, 2, 2], plastic dict), e.g. snow's
                          singular-value clamp with the change of volume moved into Jp.
    ``reset(F)``          F [n, 2, 2] after the step and the projection, e.g. the fluid's sqrt(J) I.

    A hook that a material does not override costs a scene nothing (no op, no stored tensor).
    """

    kernel_id: Optional[int] = None
    plastic_state: tuple[str, ...] = ()

    def stress(self, F: torch.Tensor, mu: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError(f"{type(self).__name__}: a material without kernel_id must define stress()")

    def initial_plastic(self, name: str, n: int, dtype: torch.dtype, device) -> torch.Tensor:
        """Initial value [n] of the plastic state ``name`` (default 1: a ratio with no plastic deformation yet)."""
        return torch.ones(n, dtype=dtype, device=device)

    def harden(self, mu: torch.Tensor, lam: torch.Tensor,
               plastic: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        return mu, lam

    def project(self, F: torch.Tensor, plastic: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict]:
        return F, plastic

    def reset(self, F: torch.Tensor) -> torch.Tensor:
        return F

    def declares(self, hook: str) -> bool:
        """Whether this material overrides ``hook`` ('stress', 'harden', 'project' or 'reset')."""
        return getattr(type(self), hook) is not getattr(Material, hook)

    @property
    def plastic(self) -> bool:
        return bool(self.plastic_state)


class FixedCorotated(Material):
    """Stomakhin et al. 2012: P = 2 mu (F - R) + lam (J - 1) J F^-T, closest rotation R with det R = +1.

    Handles inverted (J < 0) and degenerate (J = 0) F; at the one configuration where R is undefined
    (F = [[a, b], [b, -a]]), R = I is used. Its energy is bounded at J = 0 (2 mu + lam / 2 per unit volume at F = 0),
    so a body driven through J = 0 can stay crushed with every value finite: ``Simulator(min_J=...)`` guards that."""

    kernel_id = KERNEL_FIXED_COROTATED


class NeoHookean(Material):
    """tau = mu (F F^T - I) + lam log(J) I. Undefined for J <= 0: a step that produces such a particle raises a
    ValueError naming it (use FixedCorotated for scenes that may invert)."""

    kernel_id = KERNEL_NEO_HOOKEAN


class Fluid(Material):
    """Weakly compressible fluid: tau = k J (J - 1) I with bulk modulus k = lam + mu (from E, nu). After every step F
    is reset to J^(1/D) I (sqrt(J) I in 2D, cbrt(J) I in 3D), which keeps J and drops the irrelevant shear (as in
    mpm88); an inverted F (J < 0, which a fluid cannot reach from J > 0 without a control) resets to 0."""

    kernel_id = KERNEL_FLUID

    def reset(self, F: torch.Tensor) -> torch.Tensor:
        D = F.shape[-1]
        if D == 2:
            J = F[:, 0, 0] * F[:, 1, 1] - F[:, 0, 1] * F[:, 1, 0]
            root = torch.sqrt(J.clamp_min(0))
        else:
            from .plasticity3d import det3

            root = torch.pow(det3(F).clamp_min(0), 1.0 / 3.0)
        eye = torch.eye(D, dtype=F.dtype, device=F.device)
        return root[:, None, None] * eye


class Snow(Material):
    """Stomakhin et al. 2013: fixed-corotated elasticity of the elastic part F_E with hardened Lame parameters
    mu e^{xi (1 - Jp)}, lam e^{xi (1 - Jp)}; after each step the singular values of F_E are clamped to
    [1 - theta_c, 1 + theta_s] and the change of volume goes into Jp. In 3D the clamp is
    :func:`mpmtorch.physics.plasticity3d.clamp_singular_values_3d` (the same rule per singular value)."""

    kernel_id = KERNEL_FIXED_COROTATED
    plastic_state = ("Jp",)

    def __init__(self, theta_c: float = 2.5e-2, theta_s: float = 7.5e-3, hardening: float = 10.0,
                 jp_min: float = 0.6, jp_max: float = 20.0):
        super().__init__()
        if not (0 < theta_c < 1 and theta_s > 0):
            raise ValueError(f"Snow: need 0 < theta_c < 1 and theta_s > 0, got {theta_c}, {theta_s}")
        self.theta_c, self.theta_s, self.hardening = float(theta_c), float(theta_s), float(hardening)
        # Jp is clamped so the exponential hardening stays finite over long horizons.
        self.jp_min, self.jp_max = float(jp_min), float(jp_max)

    def harden(self, mu, lam, plastic):
        h = torch.exp(self.hardening * (1.0 - plastic["Jp"]))
        return mu * h, lam * h

    def project(self, F, plastic):
        if F.shape[-1] == 3:
            from .plasticity3d import clamp_singular_values_3d

            Fc, ratio = clamp_singular_values_3d(F, 1.0 - self.theta_c, 1.0 + self.theta_s)
        else:
            Fc, ratio = clamp_singular_values_2d(F, 1.0 - self.theta_c, 1.0 + self.theta_s)
        return Fc, {"Jp": (plastic["Jp"] * ratio).clamp(self.jp_min, self.jp_max)}


class TorchStress(Material):
    """A user-defined Kirchhoff stress ``fn(F [n, 2, 2], mu [n], lam [n]) -> tau [n, 2, 2]`` in torch.

    ``fn`` may be any differentiable callable or an ``nn.Module`` (e.g. a small network); its parameters are
    registered with the simulator, so ``sim.parameters()`` and autograd reach them."""

    def __init__(self, fn: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]):
        super().__init__()
        if not callable(fn):
            raise TypeError(f"TorchStress: fn must be callable, got {type(fn).__name__}")
        self.fn = fn  # an nn.Module assigned here becomes a submodule

    def stress(self, F, mu, lam):
        tau = self.fn(F, mu, lam)
        if not isinstance(tau, torch.Tensor) or tau.shape != F.shape:
            raise ValueError(f"TorchStress: fn must return a tensor of shape {list(F.shape)}, got "
                             f"{list(tau.shape) if isinstance(tau, torch.Tensor) else type(tau).__name__}")
        return tau


def _closest_rotation(F: torch.Tensor) -> torch.Tensor:
    a = F[:, 0, 0] + F[:, 1, 1]
    b = F[:, 1, 0] - F[:, 0, 1]
    r2 = a * a + b * b
    ok = r2 > 1e-24
    r = torch.sqrt(torch.where(ok, r2, torch.ones_like(r2)))  # no sqrt backward at 0 (NaN)
    c = torch.where(ok, a / r, torch.ones_like(a))
    s = torch.where(ok, b / r, torch.zeros_like(b))
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def clamp_singular_values_2d(F: torch.Tensor, lo: float, hi: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Project F [n, 2, 2] so its singular values lie in [lo, hi]; returns (F_clamped, det F / det F_clamped).

    Closed form through the polar decomposition F = R S and the eigen-decomposition of the symmetric S. Particles
    that need no clamping keep F exactly (and an identity Jacobian): the eigenvectors, whose gradient is singular for
    equal singular values, are only evaluated where a clamp is active.
    """
    R = _closest_rotation(F)
    S = R.transpose(1, 2) @ F
    a, b, c = S[:, 0, 0], 0.5 * (S[:, 0, 1] + S[:, 1, 0]), S[:, 1, 1]
    mean = 0.5 * (a + c)
    rad = torch.sqrt((0.5 * (a - c)) ** 2 + b * b + 1e-30)
    s1, s2 = mean + rad, mean - rad
    active = (s1 > hi) | (s2 < lo)
    if not bool(active.any()):
        return F, torch.ones_like(F[:, 0, 0])
    # Well-conditioned stand-in where inactive, so no NaN flows through the unused branch's backward.
    safe = active & (rad > 1e-9)
    a_s = torch.where(safe, a, torch.ones_like(a))
    b_s = torch.where(safe, b, torch.zeros_like(b))
    c_s = torch.where(safe, c, torch.full_like(c, 2.0))
    theta = 0.5 * torch.atan2(2.0 * b_s, a_s - c_s)
    cs, sn = torch.cos(theta), torch.sin(theta)
    V = torch.stack([torch.stack([cs, -sn], -1), torch.stack([sn, cs], -1)], -2)
    mean_s = 0.5 * (a_s + c_s)
    rad_s = torch.sqrt((0.5 * (a_s - c_s)) ** 2 + b_s * b_s)
    sig = torch.stack([mean_s + rad_s, mean_s - rad_s], -1)
    sig_c = sig.clamp(lo, hi)
    S_c = V @ torch.diag_embed(sig_c) @ V.transpose(1, 2)
    # Where rad ~ 0 but active (isotropic S), clamping is isotropic: S_c = clamp(mean) I.
    iso = active & ~safe
    eye = torch.eye(2, dtype=F.dtype, device=F.device).expand_as(F)
    S_c = torch.where(iso[:, None, None], mean.clamp(lo, hi)[:, None, None] * eye, S_c)
    F_c = torch.where(active[:, None, None], R @ S_c, F)
    det = lambda M: M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] * M[:, 1, 0]  # noqa: E731
    ratio = torch.where(active, det(F) / det(F_c), torch.ones_like(a))
    return F_c, ratio
