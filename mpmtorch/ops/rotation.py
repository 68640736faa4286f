"""Closest rotations (2D closed form, 3D polar decomposition) and the 3D Kirchhoff stresses, in torch.

The torch twin of ``csrc/include/mpmtorch/rotation3.h`` (and of the 2D rotation in ``material.h``): same maths, same
singular-set rule, so the header's numbers are checked against these in tests.

Closest rotation R of F [N, D, D], det R = +1, F = R S with S = R^T F symmetric.

* 2D: R = [[c, -s], [s, c]], (c, s) = (a, b) / r, a = F00 + F11, b = F10 - F01, r = |(a, b)|. Where
  r <= eps (F = [[a, b], [b, -a]], det F <= 0) R is undefined: R = I, locally constant.
* 3D: the rotation-signed SVD F = U diag(sigma) V^T, det U = det V = +1, the smallest singular value negated when
  det F < 0 (Irving et al. 2004), R = U V^T. For det F < 0, R is the rotation closest to F (not the orthogonal polar
  factor, whose det is -1) and S is symmetric and indefinite. Backward (:class:`ClosestRotation3d`): with
  K = tr(S) I - S = V diag(s2 + s3, s1 + s3, s1 + s2) V^T, the rotation's VJP is dL/dF = R [K^+ g]_x,
  g = (A21 - A12, A02 - A20, A10 - A01), A = R^T dL/dR. Only sums of singular values appear, so it is finite and
  exact at repeated singular values (F = I); where s_j + s_k <= eps (R not differentiable: an inverted F with
  |s3| = s2, or rank F <= 1) that direction is dropped.

Stresses (Kirchhoff tau = P F^T [N, 3, 3], mu and lam [N] Lame parameters in Pa): fixed-corotated
tau = 2 mu (F - R) F^T + lam (J - 1) J I; neo-Hookean tau = mu (F F^T - I) + lam log(J) I (ValueError for J <= 0);
weakly compressible fluid tau = (lam + mu) J (J - 1) I. Material ids as :mod:`mpmtorch.physics.materials`.
"""

from __future__ import annotations

import torch

__all__ = [
    "ROTATION_SINGULAR_EPS",
    "closest_rotation_2d",
    "closest_rotation_3d",
    "closest_rotation_3d_vjp",
    "signed_svd_3d",
    "ClosestRotation3d",
    "closest_rotation",
    "cofactor_3d",
    "fixed_corotated_stress_3d",
    "neo_hookean_stress_3d",
    "fluid_stress_3d",
    "kirchhoff_stress_3d",
]

# Same thresholds as rotation_singular_eps (material.h) and rotation3_singular_eps (rotation3.h).
ROTATION_SINGULAR_EPS = {torch.float32: 1e-6, torch.float64: 1e-12}


def _eps(dtype: torch.dtype) -> float:
    if dtype not in ROTATION_SINGULAR_EPS:
        raise TypeError(f"closest rotation: F must be float32 or float64, got {dtype}")
    return ROTATION_SINGULAR_EPS[dtype]


def _check(op: str, F: torch.Tensor, D: int) -> None:
    if not isinstance(F, torch.Tensor):
        raise TypeError(f"{op}: F must be a torch.Tensor, got {type(F).__name__}")
    if F.dim() != 3 or tuple(F.shape[1:]) != (D, D):
        raise ValueError(f"{op}: F must have shape [N, {D}, {D}], got {list(F.shape)}")
    _eps(F.dtype)


def closest_rotation_2d(F: torch.Tensor) -> torch.Tensor:
    """Closest rotation [N, 2, 2] of F [N, 2, 2] in closed form (module docstring); differentiable by autograd."""
    _check("closest_rotation_2d", F, 2)
    a = F[:, 0, 0] + F[:, 1, 1]
    b = F[:, 1, 0] - F[:, 0, 1]
    eps = _eps(F.dtype)
    r2 = a * a + b * b
    ok = r2 > eps * eps
    # sqrt is only differentiated where it is used: at r = 0 its backward would put 0 * inf = NaN into grad_F.
    r = torch.sqrt(torch.where(ok, r2, torch.ones_like(r2)))
    c = torch.where(ok, a / r, torch.ones_like(a))
    s = torch.where(ok, b / r, torch.zeros_like(b))
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def signed_svd_3d(F: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rotation-signed SVD of F [N, 3, 3]: (U [N, 3, 3], sigma [N, 3], V [N, 3, 3]), F = U diag(sigma) V^T,
    det U = det V = +1, sigma_1 >= sigma_2 >= |sigma_3|, sign(sigma_3) = sign(det F). Not differentiable."""
    with torch.no_grad():
        U, sigma, Vh = torch.linalg.svd(F)
        V = Vh.transpose(1, 2).clone()
        U = U.clone()
        sigma = sigma.clone()
        flip_v = torch.linalg.det(V) < 0
        V[:, :, 2] = torch.where(flip_v[:, None], -V[:, :, 2], V[:, :, 2])
        U[:, :, 2] = torch.where(flip_v[:, None], -U[:, :, 2], U[:, :, 2])
        flip_u = torch.linalg.det(U) < 0
        U[:, :, 2] = torch.where(flip_u[:, None], -U[:, :, 2], U[:, :, 2])
        sigma[:, 2] = torch.where(flip_u, -sigma[:, 2], sigma[:, 2])
    return U, sigma, V


def _skew(w: torch.Tensor) -> torch.Tensor:
    """[w]_x [N, 3, 3] of w [N, 3]."""
    z = torch.zeros_like(w[:, 0])
    return torch.stack([
        torch.stack([z, -w[:, 2], w[:, 1]], -1),
        torch.stack([w[:, 2], z, -w[:, 0]], -1),
        torch.stack([-w[:, 1], w[:, 0], z], -1),
    ], -2)


def closest_rotation_3d_vjp(R: torch.Tensor, sigma: torch.Tensor, V: torch.Tensor,
                            grad_R: torch.Tensor) -> torch.Tensor:
    """dL/dF [N, 3, 3] from dL/dR [N, 3, 3] at the polar decomposition (R, sigma, V) of F (module docstring)."""
    A = R.transpose(1, 2) @ grad_R
    g = torch.stack([A[:, 2, 1] - A[:, 1, 2], A[:, 0, 2] - A[:, 2, 0], A[:, 1, 0] - A[:, 0, 1]], -1)  # [N, 3]
    k = torch.stack([sigma[:, 1] + sigma[:, 2], sigma[:, 0] + sigma[:, 2], sigma[:, 0] + sigma[:, 1]], -1)
    ok = k > _eps(R.dtype)
    inv = torch.where(ok, 1.0 / torch.where(ok, k, torch.ones_like(k)), torch.zeros_like(k))
    gv = (V.transpose(1, 2) @ g[:, :, None])[:, :, 0] * inv
    y = (V @ gv[:, :, None])[:, :, 0]
    return R @ _skew(y)


class ClosestRotation3d(torch.autograd.Function):
    """R(F) with the safe closed-form backward of the module docstring (first order)."""

    @staticmethod
    def forward(ctx, F):
        U, sigma, V = signed_svd_3d(F)
        R = U @ V.transpose(1, 2)
        ctx.save_for_backward(R, sigma, V)
        return R

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_R):
        R, sigma, V = ctx.saved_tensors
        return closest_rotation_3d_vjp(R, sigma, V, grad_R)


def closest_rotation_3d(F: torch.Tensor) -> torch.Tensor:
    """Closest rotation [N, 3, 3] (det +1) of F [N, 3, 3]; differentiable, finite at repeated singular values."""
    _check("closest_rotation_3d", F, 3)
    if F.shape[0] == 0:
        return F * 0.0
    return ClosestRotation3d.apply(F)


def closest_rotation(F: torch.Tensor) -> torch.Tensor:
    """Closest rotation of F [N, D, D] for D = 2 or 3."""
    if isinstance(F, torch.Tensor) and F.dim() == 3 and F.shape[1] == F.shape[2] == 2:
        return closest_rotation_2d(F)
    _check("closest_rotation", F, 3)
    return closest_rotation_3d(F)


def cofactor_3d(F: torch.Tensor) -> torch.Tensor:
    """cof(F) = J F^-T [N, 3, 3], written out (finite at J = 0)."""
    rows = []
    for i in range(3):
        i1, i2 = (i + 1) % 3, (i + 2) % 3
        rows.append(torch.stack([F[:, i1, (j + 1) % 3] * F[:, i2, (j + 2) % 3]
                                 - F[:, i1, (j + 2) % 3] * F[:, i2, (j + 1) % 3] for j in range(3)], -1))
    return torch.stack(rows, -2)


def _det(F: torch.Tensor) -> torch.Tensor:
    return (F[:, 0] * cofactor_3d(F)[:, 0]).sum(-1)


def fixed_corotated_stress_3d(F: torch.Tensor, mu: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
    """tau = 2 mu (F - R) F^T + lam (J - 1) J I [N, 3, 3]; F [N, 3, 3], mu, lam [N] (Pa)."""
    _check("fixed_corotated_stress_3d", F, 3)
    R = closest_rotation_3d(F)
    J = _det(F)
    P = 2.0 * mu[:, None, None] * (F - R) + (lam * (J - 1.0))[:, None, None] * cofactor_3d(F)
    return P @ F.transpose(1, 2)


def neo_hookean_stress_3d(F: torch.Tensor, mu: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
    """tau = mu (F F^T - I) + lam log(J) I [N, 3, 3]. Raises ValueError naming a particle with J <= 0."""
    _check("neo_hookean_stress_3d", F, 3)
    J = _det(F)
    bad = ~(J > 0)
    if bool(bad.any()):
        p = int(torch.nonzero(bad)[0])
        raise ValueError(f"neo_hookean_stress_3d: neo-Hookean stress is undefined for J = det F <= 0, and particle "
                         f"{p} has J = {float(J[p])}.")
    eye = torch.eye(3, dtype=F.dtype, device=F.device)
    return mu[:, None, None] * (F @ F.transpose(1, 2) - eye) + (lam * torch.log(J))[:, None, None] * eye


def fluid_stress_3d(F: torch.Tensor, mu: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
    """tau = (lam + mu) J (J - 1) I [N, 3, 3]."""
    _check("fluid_stress_3d", F, 3)
    J = _det(F)
    eye = torch.eye(3, dtype=F.dtype, device=F.device)
    return ((lam + mu) * J * (J - 1.0))[:, None, None] * eye


def kirchhoff_stress_3d(F: torch.Tensor, mu: torch.Tensor, lam: torch.Tensor, material: torch.Tensor) -> torch.Tensor:
    """3D twin of ``mpmtorch.ops.reference.kirchhoff_stress``: tau [N, 3, 3] per material id (0, 1, 2) [N]."""
    _check("kirchhoff_stress_3d", F, 3)
    if bool(((material < 0) | (material > 2)).any()):
        raise ValueError("kirchhoff_stress_3d: material ids must be 0, 1 or 2.")
    if F.shape[0] == 0:
        return F * 0.0
    tau = torch.zeros_like(F)
    for mid, fn in ((0, fixed_corotated_stress_3d), (1, neo_hookean_stress_3d), (2, fluid_stress_3d)):
        sel = material == mid
        if bool(sel.any()):
            idx = torch.nonzero(sel)[:, 0]
            tau = tau.index_put((idx,), fn(F[idx], mu[idx], lam[idx]))
    return tau
