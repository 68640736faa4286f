"""Snow's plastic projection in 3D: the singular values of F [n, 3, 3] clamped to [lo, hi], with exact, finite
gradients where singular values repeat (F = I is such a point).

The 2D rule (:func:`mpmtorch.physics.materials.clamp_singular_values_2d`) applied per singular value. Through the
polar decomposition F = R S (R the rotation-signed closest rotation of :mod:`mpmtorch.ops.rotation`, det R = +1, S =
R^T F symmetric, its eigenvalues the signed singular values: the smallest is negative for det F < 0, as in 2D):

    F_c = R g(S),   g(S) = V diag(clamp(lambda_i, lo, hi)) V^T   for S = V diag(lambda) V^T.

g is a matrix function of a symmetric matrix. Its derivative is the Daleckii-Krein formula
dg = V (G o (V^T dS V)) V^T with the divided differences G_ij = (clamp(l_i) - clamp(l_j)) / (l_i - l_j) (i != j) and
G_ii = clamp'(l_i) (1 inside [lo, hi], 0 outside). For a piecewise-linear clamp G_ij lies in [0, 1]: nothing divides by
l_i - l_j without the numerator vanishing with it, so the derivative stays finite and exact at repeated eigenvalues
(where eigenvectors are not unique, G is constant on the repeated block, and the formula does not depend on the basis
``eigh`` chose). The rotation's derivative is ClosestRotation3d's (finite at repeated singular values).

Particles whose singular values already lie in [lo, hi] keep F exactly (and an identity Jacobian); the rest go
through the formula above. The volume ratio det F / det F_c (snow's Jp update) is computed from the closed-form
determinants, differentiably.
"""

from __future__ import annotations

import torch

from ..ops.rotation import closest_rotation_3d, cofactor_3d, signed_svd_3d

__all__ = ["SymmetricClamp", "clamp_symmetric", "clamp_singular_values_3d", "det3"]

# Eigenvalue gaps below this (relative to the larger magnitude) use clamp' for the divided difference.
EQUAL_EIGENVALUE_RTOL = {torch.float32: 1e-6, torch.float64: 1e-13}


def det3(F: torch.Tensor) -> torch.Tensor:
    """det F [n] of F [n, 3, 3] by cofactors (differentiable)."""
    return (F[:, 0] * cofactor_3d(F)[:, 0]).sum(-1)


class SymmetricClamp(torch.autograd.Function):
    """g(S) = V diag(clamp(lambda, lo, hi)) V^T of symmetric S [n, 3, 3] (the lower triangle is read, as by
    ``torch.linalg.eigh``); backward by the Daleckii-Krein divided differences (module docstring)."""

    @staticmethod
    def forward(ctx, S, lo: float, hi: float):
        lam, V = torch.linalg.eigh(S)
        lam_c = lam.clamp(lo, hi)
        ctx.save_for_backward(lam, lam_c, V)
        ctx.bounds = (lo, hi)
        return V @ torch.diag_embed(lam_c) @ V.transpose(1, 2)

    @staticmethod
    def backward(ctx, grad):
        lam, lam_c, V = ctx.saved_tensors
        lo, hi = ctx.bounds
        li, lj = lam[:, :, None], lam[:, None, :]
        gap = li - lj
        scale = torch.maximum(li.abs(), lj.abs()).clamp_min(1.0)
        equal = gap.abs() <= EQUAL_EIGENVALUE_RTOL[lam.dtype] * scale
        inside = ((lam >= lo) & (lam <= hi)).to(lam.dtype)  # clamp' (the kink counts as inside)
        deriv = 0.5 * (inside[:, :, None] + inside[:, None, :])
        divided = (lam_c[:, :, None] - lam_c[:, None, :]) / torch.where(equal, torch.ones_like(gap), gap)
        G = torch.where(equal, deriv, divided)
        sym = 0.5 * (grad + grad.transpose(1, 2))
        M = V.transpose(1, 2) @ sym @ V
        out = V @ (G * M) @ V.transpose(1, 2)
        return out, None, None


def clamp_symmetric(S: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """:class:`SymmetricClamp` of S [n, 3, 3], symmetrized first, so the gradient is that of a function of the
    symmetric part (what S = R^T F is mathematically)."""
    return SymmetricClamp.apply(0.5 * (S + S.transpose(1, 2)), float(lo), float(hi))


def clamp_singular_values_3d(F: torch.Tensor, lo: float, hi: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Project F [n, 3, 3] so its (signed) singular values lie in [lo, hi]; returns (F_clamped, det F / det F_clamped).

    Differentiable with finite gradients at repeated singular values; particles that need no clamp keep F exactly
    (module docstring)."""
    if F.dim() != 3 or tuple(F.shape[1:]) != (3, 3):
        raise ValueError(f"clamp_singular_values_3d: F must be [n, 3, 3], got {list(F.shape)}")
    if not 0 < lo <= hi:
        raise ValueError(f"clamp_singular_values_3d: need 0 < lo <= hi, got lo={lo}, hi={hi}")
    ones = torch.ones(F.shape[0], dtype=F.dtype, device=F.device)
    if F.shape[0] == 0:
        return F, ones
    _, sigma, _ = signed_svd_3d(F.detach())  # sigma_1 >= sigma_2 >= |sigma_3|, sign(sigma_3) = sign(det F)
    active = (sigma.max(1).values > hi) | (sigma.min(1).values < lo)
    if not bool(active.any()):
        return F, ones
    idx = torch.nonzero(active).flatten()
    Fa = F[idx]
    R = closest_rotation_3d(Fa)
    S = R.transpose(1, 2) @ Fa
    Fc = R @ clamp_symmetric(S, lo, hi)
    ratio = det3(Fa) / det3(Fc)
    return F.index_copy(0, idx, Fc), ones.index_copy(0, idx, ratio)
