"""csrc/include/mpmtorch/rotation3.h, compiled standalone by the system C++ compiler (tests/cpp/test_rotation3.cpp)
and compared with its torch twin mpmtorch.ops.rotation: R, the VJP of R, the 3D Kirchhoff stress and its VJP.

The header's R (Newton's polar iteration where it converges, else its SVD: Jacobi on F^T F + Gram-Schmidt) and the
twin's (LAPACK) are computed independently, so agreement checks the header's forward; the twin's backward is checked
by gradcheck in test_rotation.py. The driver also prints each of the header's two paths on its own, so they are
compared with each other.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

from mpmtorch.ops import rotation as rot

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "tests" / "cpp" / "test_rotation3.cpp"
CXX = os.environ.get("CXX", "g++")
F64 = torch.float64
TOL = {64: 1e-10, 32: 2e-4}

pytestmark = pytest.mark.skipif(shutil.which(CXX) is None, reason=f"no C++ compiler {CXX!r} on this machine")


@pytest.fixture(scope="module")
def driver(tmp_path_factory):
    exe = tmp_path_factory.mktemp("rotation3") / "test_rotation3"
    cmd = [CXX, "-std=c++17", "-O1", "-Wall", "-Wextra", "-Werror", "-I", str(ROOT / "csrc" / "include"),
           str(SOURCE), "-o", str(exe)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, f"compiling {SOURCE.name} failed:\n{done.stderr}"
    return exe


def run(driver, dtype_bits: int, F: torch.Tensor, G: torch.Tensor, mu: torch.Tensor, lam: torch.Tensor,
        material: torch.Tensor) -> dict[str, torch.Tensor]:
    lines = []
    for k in range(F.shape[0]):
        vals = [f"{v:.17g}" for v in torch.cat([F[k].reshape(-1), G[k].reshape(-1)]).tolist()]
        lines.append(f"{dtype_bits} {int(material[k])} {float(mu[k]):.17g} {float(lam[k]):.17g} " + " ".join(vals))
    done = subprocess.run([str(driver)], input="\n".join(lines) + "\n", capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    out = torch.tensor([[float(v) for v in line.split()] for line in done.stdout.strip().splitlines()], dtype=F64)
    assert out.shape == (F.shape[0], 76)
    return {"R": out[:, 0:9].reshape(-1, 3, 3), "grad_F_rotation": out[:, 9:18].reshape(-1, 3, 3),
            "tau": out[:, 18:27].reshape(-1, 3, 3), "grad_F": out[:, 27:36].reshape(-1, 3, 3),
            "grad_mu": out[:, 36], "grad_lam": out[:, 37], "ok": out[:, 38], "newton": out[:, 39] == 1,
            "R_newton": out[:, 40:49].reshape(-1, 3, 3), "K_inv_newton": out[:, 49:58].reshape(-1, 3, 3),
            "R_svd": out[:, 58:67].reshape(-1, 3, 3), "K_inv_svd": out[:, 67:76].reshape(-1, 3, 3)}


def cases() -> torch.Tensor:
    from test_rotation import CASES_3D, random_F, with_singular_values  # noqa: E402  (same folder)

    parts = [CASES_3D[k]() for k in sorted(CASES_3D)]
    parts += [random_F(8, 40, scale=0.8), random_F(8, 41, scale=0.8, sign=-1),
              with_singular_values((3.0, 0.2, 0.05), 3, 42), with_singular_values((1e3, 1.0, 1e-2), 2, 43),
              torch.diag(torch.tensor([2.0, -1.0, -1.0], dtype=F64))[None]]
    return torch.cat(parts)


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    scale = max(float(b.abs().max()), 1e-30)
    return float((a - b).abs().max()) / scale


@pytest.mark.parametrize("bits", [64, 32])
def test_header_rotation_and_stress_match_torch_twin(driver, bits):
    F = cases()
    n = F.shape[0]
    gen = torch.Generator().manual_seed(0)
    G = torch.randn(n, 3, 3, generator=gen, dtype=F64)
    mu = 0.5 + torch.rand(n, generator=gen, dtype=F64)
    lam = 0.5 + torch.rand(n, generator=gen, dtype=F64)
    if bits == 32:  # compare at the inputs the header actually sees
        F, G, mu, lam = (t.float().double() for t in (F, G, mu, lam))
    J = torch.linalg.det(F)
    for mid in (0, 1, 2):
        material = torch.full((n,), mid, dtype=torch.int32)
        if mid == 1:
            material = torch.where(J > 0, material, torch.zeros_like(material))
        got = run(driver, bits, F, G, mu, lam, material)
        U, sigma, V = rot.signed_svd_3d(F)
        R = U @ V.transpose(1, 2)
        assert rel(got["R"], R) < TOL[bits], f"R differs by {rel(got['R'], R):.2e}"
        gR = rot.closest_rotation_3d_vjp(R, sigma, V, G)
        assert rel(got["grad_F_rotation"], gR) < TOL[bits] * 10
        Fr = F.clone().requires_grad_(True)
        mur, lamr = mu.clone().requires_grad_(True), lam.clone().requires_grad_(True)
        tau = rot.kirchhoff_stress_3d(Fr, mur, lamr, material)
        gF, gmu, glam = torch.autograd.grad((tau * G).sum(), (Fr, mur, lamr))
        # In float32 the stress of F with condition number 1e5 is itself ill-conditioned (J and cof(F) cancel to
        # ~1e-2 relative), whatever the rotation does: compare the stress only where kappa(F) < 1e4 there.
        kappa = torch.linalg.svdvals(F)
        keep = (kappa[:, 0] < 1e4 * kappa[:, 2]) if bits == 32 else torch.ones(n, dtype=torch.bool)
        assert rel(got["tau"][keep], tau.detach()[keep]) < TOL[bits], f"material {mid}: tau differs"
        err = rel(got["grad_F"][keep], gF[keep])
        assert err < TOL[bits] * 10, f"material {mid}: grad_F differs by {err:.2e}"
        assert rel(got["grad_mu"][keep], gmu[keep]) < TOL[bits] * 10
        assert rel(got["grad_lam"][keep], glam[keep]) < TOL[bits] * 10
        assert bool((got["ok"] == 1).all())


def test_header_degenerate_inputs(driver):
    F = torch.stack([torch.zeros(3, 3, dtype=F64), torch.eye(3, dtype=F64),
                     torch.outer(torch.tensor([1.0, 2.0, 3.0], dtype=F64), torch.tensor([0.5, -1.0, 2.0], dtype=F64)),
                     torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=F64)),
                     torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=F64))])
    n = F.shape[0]
    G = torch.randn(n, 3, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    ones = torch.ones(n, dtype=F64)
    for bits in (64, 32):
        got = run(driver, bits, F, G, ones, ones, torch.zeros(n, dtype=torch.int32))
        for key in ("R", "grad_F_rotation", "tau", "grad_F"):
            assert torch.isfinite(got[key]).all(), key
        R = got["R"]
        eye = torch.eye(3, dtype=F64).expand_as(R)
        assert float((R.transpose(1, 2) @ R - eye).abs().max()) < TOL[bits]
        assert float((torch.linalg.det(R) - 1).abs().max()) < TOL[bits]
        torch.testing.assert_close(R[0], torch.eye(3, dtype=F64))  # F = 0 -> R = I
        torch.testing.assert_close(got["grad_F_rotation"][1], 0.5 * (G[1] - G[1].T), rtol=0, atol=10 * TOL[bits])
    # A neo-Hookean particle with J <= 0 is reported (ok = 0), its stress and gradients zero.
    got = run(driver, 64, F[3:4], G[3:4], ones[:1], ones[:1], torch.ones(1, dtype=torch.int32))
    assert int(got["ok"][0]) == 0 and float(got["tau"].abs().max()) == 0.0 and float(got["grad_F"].abs().max()) == 0


@pytest.mark.parametrize("bits,scales", [(64, (1e-150, 1e-20, 1e-6, 1e6, 1e20, 1e150)),
                                         (32, (1e-15, 1e-6, 1e-3, 1e3, 1e6, 1e15))])
def test_header_rotation_is_the_same_at_any_scale_of_f(driver, bits, scales):
    """R(s F) = R(F) for s > 0: the Jacobi sweeps work on F^T F scaled to entries of at most 1, so tiny and huge F
    (F^T F near the ends of the floating-point range, where the rotation's squares would underflow or overflow)
    get the rotation of F."""
    F = cases()
    F = F[torch.linalg.svdvals(F)[:, 2] > 1e-3 * torch.linalg.svdvals(F)[:, 0]]  # well-conditioned: R well defined
    n = F.shape[0]
    G = torch.randn(n, 3, 3, generator=torch.Generator().manual_seed(2), dtype=F64)
    ones, fc = torch.ones(n, dtype=F64), torch.zeros(n, dtype=torch.int32)
    if bits == 32:
        F = F.float().double()
    U, _, V = rot.signed_svd_3d(F)
    R = U @ V.transpose(1, 2)
    for s in scales:
        Fs = F * s
        if bits == 32:
            Fs = Fs.float().double()
        got = run(driver, bits, Fs, G, ones, ones, fc)
        assert torch.isfinite(got["R"]).all(), f"scale {s:g}: R not finite"
        assert rel(got["R"], R) < TOL[bits] * 10, f"scale {s:g}: R differs by {rel(got['R'], R):.2e}"


@pytest.mark.parametrize("bits", [64, 32])
def test_header_newton_and_svd_paths_agree_and_each_takes_its_cases(driver, bits):
    """closest_rotation_3d takes Newton's iteration where it converges (det F > 0, singular values within about
    0.07..13) and the SVD elsewhere. Where Newton converges the two paths are independent computations
    of the same R and K^+ = (tr(S) I - S)^+: they agree with each other and with the twin to rounding, R orthogonal to
    rounding. Inverted, rank-deficient and badly conditioned F take the SVD."""
    from test_rotation import random_F, with_singular_values  # noqa: E402  (same folder)

    newton_cases = torch.cat([random_F(24, 60, scale=0.1), torch.eye(3, dtype=F64)[None],
                              with_singular_values((1.2, 1.0, 0.85), 4, 61),
                              with_singular_values((4.0, 1.0, 0.5), 4, 62),
                              with_singular_values((1.0, 1.0 + 1e-9, 2.0), 2, 63)])
    svd_cases = torch.cat([random_F(8, 64, scale=0.3, sign=-1), with_singular_values((1e3, 1.0, 1e-2), 2, 65),
                           with_singular_values((1.0, 1.0, 1e-6), 2, 66), torch.zeros(1, 3, 3, dtype=F64),
                           torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=F64))[None]])
    F = torch.cat([newton_cases, svd_cases])
    if bits == 32:
        F = F.float().double()
    n, k = F.shape[0], newton_cases.shape[0]
    G = torch.randn(n, 3, 3, generator=torch.Generator().manual_seed(3), dtype=F64)
    got = run(driver, bits, F, G, torch.ones(n, dtype=F64), torch.ones(n, dtype=F64), torch.zeros(n, dtype=torch.int32))
    missed = (~got["newton"][:k]).nonzero().flatten().tolist()
    claimed = (got["newton"][k:]).nonzero().flatten().tolist()
    assert not missed, f"Newton's iteration did not converge for cases {missed}"
    assert not claimed, f"Newton's iteration claimed SVD cases {claimed}"
    # closest_rotation_3d returns each lane's path: Newton's R where it converged, the SVD's elsewhere.
    assert torch.equal(got["R"][:k], got["R_newton"][:k]) and torch.equal(got["R"][k:], got["R_svd"][k:])
    ulp = 2.0 ** -52 if bits == 64 else 2.0 ** -23
    Fn = F[:k]
    U, sigma, V = rot.signed_svd_3d(Fn)
    R_twin = U @ V.transpose(1, 2)
    pair = (sigma[:, [1, 0, 0]] + sigma[:, [2, 2, 1]])  # sigma_j + sigma_k, the eigenvalues of K
    K_inv_twin = V @ torch.diag_embed(1.0 / pair) @ V.transpose(1, 2)
    eye = torch.eye(3, dtype=F64).expand(k, 3, 3)
    R_n = got["R_newton"][:k]
    assert float((R_n.transpose(1, 2) @ R_n - eye).abs().max()) < 8 * ulp
    for name, a, b, tol in (("R newton / svd", R_n, got["R_svd"][:k], 24 * ulp),
                            ("R newton / twin", R_n, R_twin, 24 * ulp),
                            ("K^+ newton / svd", got["K_inv_newton"][:k], got["K_inv_svd"][:k], 48 * ulp),
                            ("K^+ newton / twin", got["K_inv_newton"][:k], K_inv_twin, 48 * ulp)):
        err = rel(a, b)
        assert err < tol, f"{name}: {err / ulp:.1f} ulps apart"
