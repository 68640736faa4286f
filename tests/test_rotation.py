"""Closest rotations (2D closed form, 3D polar with the safe backward) and the 3D stresses of mpmtorch.ops.rotation.

Float64 gradcheck at random F, the rest state F = I, nearly repeated singular values (1, 1 + 1e-9, 2) and inverted
F (det F < 0). R is checked against an SVD polar decomposition for det F > 0 and against its definition for
det F < 0: a rotation (R^T R = I, det R = +1) with S = R^T F symmetric (indefinite: one negative eigenvalue) that is
closer to F than any other rotation tried.
"""

from __future__ import annotations

import math

import pytest
import torch

from mpmtorch.ops import reference
from mpmtorch.ops import rotation as rot

F64 = torch.float64


def random_rotations(n: int, gen: torch.Generator, D: int = 3) -> torch.Tensor:
    Q, Rr = torch.linalg.qr(torch.randn(n, D, D, generator=gen, dtype=F64))
    Q = Q * torch.sign(torch.diagonal(Rr, dim1=1, dim2=2))[:, None, :]
    flip = torch.linalg.det(Q) < 0
    Q[:, :, 0] = torch.where(flip[:, None], -Q[:, :, 0], Q[:, :, 0])
    return Q


def with_singular_values(sigma, n: int, seed: int, D: int = 3) -> torch.Tensor:
    """[n, D, D] matrices U diag(sigma) V^T with random rotations U, V."""
    gen = torch.Generator().manual_seed(seed)
    U, V = random_rotations(n, gen, D), random_rotations(n, gen, D)
    return U @ torch.diag(torch.tensor(sigma, dtype=F64)) @ V.transpose(1, 2)


def random_F(n: int, seed: int, D: int = 3, scale: float = 0.3, sign: int = 1) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    F = torch.eye(D, dtype=F64) + scale * torch.randn(n, D, D, generator=gen, dtype=F64)
    if sign < 0:
        F[:, 0] = -F[:, 0]  # a reflection: det changes sign
    keep = torch.sign(torch.linalg.det(F)) == sign
    return F[keep]


def svd_polar_rotation(F: torch.Tensor) -> torch.Tensor:
    """The orthogonal polar factor U V^T (det +1 when det F > 0)."""
    U, _, Vh = torch.linalg.svd(F)
    return U @ Vh


CASES_3D = {
    "random": lambda: random_F(8, 0),
    "identity": lambda: torch.eye(3, dtype=F64).repeat(2, 1, 1),
    "near_repeated": lambda: with_singular_values((1.0, 1.0 + 1e-9, 2.0), 4, 1),
    "repeated_exactly": lambda: torch.diag(torch.tensor([1.5, 1.5, 0.7], dtype=F64)).repeat(1, 1, 1),
    "inverted": lambda: random_F(8, 2, sign=-1),
    "inverted_spread": lambda: with_singular_values((2.0, 1.0, -0.3), 4, 3),
}


# ------------------------------------------------------------------------------------------------ forward, 3D


@pytest.mark.parametrize("case", ["random", "identity", "near_repeated", "repeated_exactly"])
def test_rotation_3d_matches_svd_polar_for_positive_det(case):
    F = CASES_3D[case]()
    assert bool((torch.linalg.det(F) > 0).all())
    R = rot.closest_rotation_3d(F)
    torch.testing.assert_close(R, svd_polar_rotation(F), rtol=0, atol=1e-12)


@pytest.mark.parametrize("case", ["inverted", "inverted_spread"])
def test_rotation_3d_definition_for_negative_det(case):
    F = CASES_3D[case]()
    assert F.shape[0] > 0 and bool((torch.linalg.det(F) < 0).all())
    R = rot.closest_rotation_3d(F)
    eye = torch.eye(3, dtype=F64).expand_as(R)
    torch.testing.assert_close(R.transpose(1, 2) @ R, eye, rtol=0, atol=1e-13)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(F.shape[0], dtype=F64), rtol=0, atol=1e-13)
    S = R.transpose(1, 2) @ F
    torch.testing.assert_close(S, S.transpose(1, 2), rtol=0, atol=1e-13)
    ev = torch.linalg.eigvalsh(S)
    assert bool((ev[:, 0] < 0).all() and (ev[:, 1] > 0).all()), "S has exactly one negative eigenvalue"
    # The smallest singular value is the flipped one: the eigenvalues of S are (-sigma_3, sigma_2, sigma_1).
    sv = torch.linalg.svdvals(F)
    torch.testing.assert_close(ev, torch.stack([-sv[:, 2], sv[:, 1], sv[:, 0]], -1), rtol=0, atol=1e-12)
    # Closest: no random rotation, nor a small perturbation of R, is closer to F.
    gen = torch.Generator().manual_seed(7)
    dist = (F - R).flatten(1).norm(dim=1)
    for Q in (random_rotations(F.shape[0], gen), R @ torch.linalg.matrix_exp(
            rot._skew(1e-3 * torch.randn(F.shape[0], 3, generator=gen, dtype=F64)))):
        assert bool(((F - Q).flatten(1).norm(dim=1) >= dist - 1e-14).all())


def test_rotation_3d_degenerate_inputs_are_finite():
    F = torch.stack([torch.zeros(3, 3, dtype=F64),
                     torch.outer(torch.tensor([1.0, 2.0, 3.0], dtype=F64), torch.tensor([0.5, -1.0, 2.0], dtype=F64)),
                     torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=F64)),
                     torch.diag(torch.tensor([2.0, 1.0, 0.0], dtype=F64))]).requires_grad_(True)
    R = rot.closest_rotation_3d(F)
    (R * torch.randn(R.shape, dtype=F64, generator=torch.Generator().manual_seed(0))).sum().backward()
    assert torch.isfinite(R).all() and torch.isfinite(F.grad).all()
    torch.testing.assert_close(torch.linalg.det(R.detach()), torch.ones(4, dtype=F64), rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------------------ gradients, 3D


@pytest.mark.parametrize("case", sorted(CASES_3D))
def test_rotation_3d_gradcheck(case):
    F = CASES_3D[case]().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(rot.closest_rotation_3d, (F,), eps=1e-6, atol=1e-8, rtol=1e-6)


def test_rotation_3d_gradient_at_identity_is_skew_part():
    # At F = I: dR = skew(dF) exactly, so the VJP of G is skew(G) = (G - G^T) / 2.
    G = torch.randn(1, 3, 3, dtype=F64, generator=torch.Generator().manual_seed(3))
    F = torch.eye(3, dtype=F64)[None].clone().requires_grad_(True)
    (rot.closest_rotation_3d(F) * G).sum().backward()
    torch.testing.assert_close(F.grad, 0.5 * (G - G.transpose(1, 2)), rtol=0, atol=1e-15)


@pytest.mark.parametrize("case", sorted(CASES_3D))
def test_fixed_corotated_3d_gradcheck(case):
    F = CASES_3D[case]().clone().requires_grad_(True)
    n = F.shape[0]
    mu = torch.linspace(0.5, 2.0, n, dtype=F64).requires_grad_(True)
    lam = torch.linspace(1.5, 0.3, n, dtype=F64).requires_grad_(True)
    assert torch.autograd.gradcheck(rot.fixed_corotated_stress_3d, (F, mu, lam), eps=1e-6, atol=1e-7, rtol=1e-6)


@pytest.mark.parametrize("case", ["random", "identity", "near_repeated"])
def test_neo_hookean_and_fluid_3d_gradcheck(case):
    F = CASES_3D[case]().clone().requires_grad_(True)
    n = F.shape[0]
    mu = torch.linspace(0.5, 2.0, n, dtype=F64).requires_grad_(True)
    lam = torch.linspace(1.5, 0.3, n, dtype=F64).requires_grad_(True)
    assert torch.autograd.gradcheck(rot.neo_hookean_stress_3d, (F, mu, lam), eps=1e-6, atol=1e-7, rtol=1e-6)
    assert torch.autograd.gradcheck(rot.fluid_stress_3d, (F, mu, lam), eps=1e-6, atol=1e-7, rtol=1e-6)


def test_stress_3d_values():
    F = random_F(6, 5)
    n = F.shape[0]
    mu, lam = torch.full((n,), 1.3, dtype=F64), torch.full((n,), 0.7, dtype=F64)
    # Rest state: no stress.
    eye = torch.eye(3, dtype=F64).repeat(n, 1, 1)
    for fn in (rot.fixed_corotated_stress_3d, rot.neo_hookean_stress_3d, rot.fluid_stress_3d):
        torch.testing.assert_close(fn(eye, mu, lam), torch.zeros_like(eye), rtol=0, atol=1e-15)
        tau = fn(F, mu, lam)
        torch.testing.assert_close(tau, tau.transpose(1, 2), rtol=0, atol=1e-13)  # Kirchhoff stress is symmetric
    # Fixed-corotated from its SVD form: tau = 2 mu (F - R) F^T + lam (J - 1) J I.
    R = svd_polar_rotation(F)
    J = torch.linalg.det(F)
    want = 2 * mu[:, None, None] * (F - R) @ F.transpose(1, 2) + (lam * (J - 1) * J)[:, None, None] * eye
    torch.testing.assert_close(rot.fixed_corotated_stress_3d(F, mu, lam), want, rtol=0, atol=1e-13)
    # Rotation invariance: tau(Q F) = Q tau(F) Q^T.
    Q = random_rotations(n, torch.Generator().manual_seed(9))
    for fn in (rot.fixed_corotated_stress_3d, rot.neo_hookean_stress_3d):
        torch.testing.assert_close(fn(Q @ F, mu, lam), Q @ fn(F, mu, lam) @ Q.transpose(1, 2), rtol=0, atol=1e-12)


def test_stress_3d_plane_strain_matches_2d_reference():
    # F = diag(F2, 1): the upper-left block of the 3D stress is the 2D stress of the reference twin.
    F2 = random_F(8, 11, D=2)
    n = F2.shape[0]
    F3 = torch.eye(3, dtype=F64).repeat(n, 1, 1)
    F3[:, :2, :2] = F2
    mu, lam = torch.linspace(0.5, 2.0, n, dtype=F64), torch.linspace(1.5, 0.3, n, dtype=F64)
    for mid in (0, 1, 2):
        material = torch.full((n,), mid, dtype=torch.int32)
        tau2 = reference.kirchhoff_stress(F2, mu, lam, material)
        tau3 = rot.kirchhoff_stress_3d(F3, mu, lam, material)
        torch.testing.assert_close(tau3[:, :2, :2], tau2, rtol=0, atol=1e-13)


def test_kirchhoff_stress_3d_errors():
    F = torch.eye(3, dtype=F64).repeat(2, 1, 1)
    F[1, 0, 0] = -1.0
    mu = lam = torch.ones(2, dtype=F64)
    with pytest.raises(ValueError, match="particle 1 has J = -1"):
        rot.kirchhoff_stress_3d(F, mu, lam, torch.ones(2, dtype=torch.int32))
    with pytest.raises(ValueError, match=r"\[N, 3, 3\]"):
        rot.closest_rotation_3d(torch.eye(3, dtype=F64))
    with pytest.raises(ValueError, match="material ids"):
        rot.kirchhoff_stress_3d(F, mu, lam, torch.full((2,), 3, dtype=torch.int32))


# ------------------------------------------------------------------------------------------------ 2D


def test_rotation_2d_matches_svd_polar_for_positive_det():
    F = random_F(16, 20, D=2)
    assert F.shape[0] > 4
    torch.testing.assert_close(rot.closest_rotation_2d(F), svd_polar_rotation(F), rtol=0, atol=1e-13)
    eye = torch.eye(2, dtype=F64).repeat(3, 1, 1)
    torch.testing.assert_close(rot.closest_rotation_2d(eye), eye, rtol=0, atol=0)


def test_rotation_2d_definition_for_negative_det():
    F = random_F(16, 21, D=2, sign=-1)
    assert F.shape[0] > 4
    R = rot.closest_rotation_2d(F)
    eye = torch.eye(2, dtype=F64).expand_as(R)
    torch.testing.assert_close(R.transpose(1, 2) @ R, eye, rtol=0, atol=1e-14)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(F.shape[0], dtype=F64), rtol=0, atol=1e-14)
    S = R.transpose(1, 2) @ F
    torch.testing.assert_close(S, S.transpose(1, 2), rtol=0, atol=1e-14)
    # Closest over a fine sweep of rotation angles.
    th = torch.linspace(0, 2 * math.pi, 3601, dtype=F64)
    Q = torch.stack([torch.stack([th.cos(), -th.sin()], -1), torch.stack([th.sin(), th.cos()], -1)], -2)
    d = (F[:, None] - Q[None]).flatten(2).norm(dim=2).min(1).values
    assert bool(((F - R).flatten(1).norm(dim=1) <= d + 1e-12).all())


def test_rotation_2d_matches_reference_stress_rotation_and_gradcheck():
    F = torch.cat([random_F(6, 22, D=2), random_F(6, 23, D=2, sign=-1), torch.eye(2, dtype=F64)[None]])
    torch.testing.assert_close(rot.closest_rotation_2d(F), rot.closest_rotation(F), rtol=0, atol=0)
    Fg = F.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(rot.closest_rotation_2d, (Fg,), eps=1e-6, atol=1e-8, rtol=1e-6)
    # The singular set F = [[a, b], [b, -a]]: R = I with zero gradient, finite.
    Fs = torch.tensor([[[0.3, 0.2], [0.2, -0.3]]], dtype=F64, requires_grad=True)
    R = rot.closest_rotation_2d(Fs)
    R.sum().backward()
    torch.testing.assert_close(R.detach(), torch.eye(2, dtype=F64)[None], rtol=0, atol=0)
    assert torch.isfinite(Fs.grad).all()
