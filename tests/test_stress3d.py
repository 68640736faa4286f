"""The 3D built-in material stress op (issue #11): mpmtorch.kirchhoff_stress and its backward op for F [N, 3, 3]
against the torch twin (mpmtorch.ops.rotation through mpmtorch.ops.reference), float64 gradcheck of the compiled
op per material, at random F, the rest state F = I, nearly repeated singular values and an inverted F; typed errors.

Shapes: F [N, 3, 3], mu / lam [N] (Pa), material [N] int32 (0 fixed-corotated, 1 neo-Hookean, 2 fluid).
"""

from __future__ import annotations

import pytest
import torch

import mpmtorch
from mpmtorch.ops import errors, reference

from test_rotation import random_F, with_singular_values

pytestmark = pytest.mark.usefixtures("one_thread")

F64 = torch.float64
MATERIALS = {"fixed_corotated": 0, "neo_hookean": 1, "fluid": 2}

CASES = {
    "random": lambda: random_F(6, 0),
    "identity": lambda: torch.eye(3, dtype=F64).repeat(3, 1, 1),
    "near_repeated": lambda: with_singular_values((1.0, 1.0 + 1e-9, 2.0), 4, 1),
    "near_repeated_triple": lambda: with_singular_values((0.9, 0.9 + 1e-10, 0.9 - 1e-10), 3, 5),
    "inverted": lambda: random_F(6, 2, sign=-1),
}


def params(F: torch.Tensor, material: int):
    n = F.shape[0]
    gen = torch.Generator().manual_seed(n)
    mu = (1.0 + torch.rand(n, generator=gen, dtype=F64)).requires_grad_()
    lam = (2.0 + torch.rand(n, generator=gen, dtype=F64)).requires_grad_()
    return mu, lam, torch.full((n,), material, dtype=torch.int32)


def cases(material: int):
    for name, make in CASES.items():
        if material == 1 and name == "inverted":
            continue  # neo-Hookean is undefined for J <= 0 (tested below)
        yield name, make


@pytest.mark.parametrize("material", MATERIALS.values(), ids=MATERIALS.keys())
@pytest.mark.parametrize("case", CASES.keys())
def test_compiled_matches_twin_and_gradients(material, case):
    if material == 1 and case == "inverted":
        pytest.skip("neo-Hookean is undefined for J <= 0")
    F = CASES[case]().contiguous()
    mu, lam, mat = params(F, material)
    Fc, Fr = F.clone().requires_grad_(), F.clone().requires_grad_()
    tau_c = mpmtorch.kirchhoff_stress(Fc, mu, lam, mat)
    tau_r = mpmtorch.kirchhoff_stress(Fr, mu, lam, mat, backend="reference")
    assert tau_c.shape == F.shape
    assert (tau_c - tau_r).abs().max().item() <= 1e-12
    G = torch.randn(F.shape, generator=torch.Generator().manual_seed(3), dtype=F64)
    gc = torch.autograd.grad(tau_c, (Fc, mu, lam), G)
    gr = torch.autograd.grad(tau_r, (Fr, mu, lam), G)
    for a, b in zip(gc, gr):
        assert (a - b).abs().max().item() <= 1e-12 * max(1.0, b.abs().max().item())


@pytest.mark.parametrize("material", MATERIALS.values(), ids=MATERIALS.keys())
@pytest.mark.parametrize("case", ["random", "identity", "near_repeated", "inverted"])
def test_gradcheck_compiled(material, case):
    if material == 1 and case == "inverted":
        pytest.skip("neo-Hookean is undefined for J <= 0")
    F = CASES[case]().contiguous().requires_grad_()
    mu, lam, mat = params(F, material)
    fn = lambda F, mu, lam: mpmtorch.kirchhoff_stress(F, mu, lam, mat)
    # near_repeated: eps = 1e-6 steps cross the 1e-9 gap, which the safe derivative (sums of sigmas) does not mind.
    assert torch.autograd.gradcheck(fn, (F, mu, lam), eps=1e-6, atol=1e-6, rtol=1e-6)


def test_rest_state_is_stress_free_and_rotation_invariant():
    R = with_singular_values((1.0, 1.0, 1.0), 4, 7)
    mu, lam, mat = params(R, 0)
    tau = mpmtorch.kirchhoff_stress(R.contiguous(), mu, lam, mat)
    assert tau.abs().max().item() <= 1e-12
    F = random_F(4, 9)
    tau_F = mpmtorch.kirchhoff_stress(F, mu.detach(), lam.detach(), mat)
    tau_RF = mpmtorch.kirchhoff_stress((R @ F).contiguous(), mu.detach(), lam.detach(), mat)
    assert torch.allclose(tau_RF, R @ tau_F @ R.transpose(1, 2), atol=1e-12, rtol=0)


def test_mixed_materials_and_float32():
    F = random_F(9, 4)
    mat = torch.tensor([0, 1, 2] * 3, dtype=torch.int32)
    mu, lam = torch.full((9,), 1.5, dtype=F64), torch.full((9,), 2.5, dtype=F64)
    tau = mpmtorch.kirchhoff_stress(F, mu, lam, mat)
    assert torch.allclose(tau, reference.kirchhoff_stress(F, mu, lam, mat), atol=1e-12, rtol=0)
    tau32 = mpmtorch.kirchhoff_stress(F.float(), mu.float(), lam.float(), mat)
    assert torch.allclose(tau32.double(), tau, atol=1e-5, rtol=1e-5)


def test_backward_op_shapes_and_empty():
    F = random_F(5, 1)
    mu, lam, mat = params(F, 0)
    gF, gmu, glam = torch.ops.mpmtorch.kirchhoff_stress_backward(torch.ones_like(F), F, mu.detach(), lam.detach(), mat)
    assert gF.shape == (F.shape[0], 3, 3) and gmu.shape == mu.shape and glam.shape == lam.shape
    e = torch.zeros(0, 3, 3, dtype=F64)
    z = torch.zeros(0, dtype=F64)
    assert mpmtorch.kirchhoff_stress(e, z, z, torch.zeros(0, dtype=torch.int32)).shape == (0, 3, 3)


@pytest.mark.parametrize("backend", ["compiled", "reference"])
def test_neo_hookean_inverted_is_a_typed_error(backend):
    F = torch.eye(3, dtype=F64).repeat(4, 1, 1)
    F[2, 0, 0] = -1.0
    mu, lam, mat = params(F, 1)
    with pytest.raises(errors.UndefinedStressError) as info:
        mpmtorch.kirchhoff_stress(F, mu.detach(), lam.detach(), mat, backend=backend)
    assert "2" in str(info.value)


@pytest.mark.parametrize("entry", ["public", "ops"])
def test_bad_shapes_are_named(entry):
    F = torch.eye(3, dtype=F64).repeat(2, 1, 1)
    mu = torch.ones(2, dtype=F64)
    mat = torch.zeros(2, dtype=torch.int32)
    fn = mpmtorch.kirchhoff_stress if entry == "public" else torch.ops.mpmtorch.kirchhoff_stress
    with pytest.raises(ValueError, match=r"mpmtorch\.kirchhoff_stress: F must"):
        fn(torch.zeros(2, 4, 4, dtype=F64), mu, mu, mat)
    with pytest.raises(ValueError, match=r"mpmtorch\.kirchhoff_stress: F must"):
        fn(torch.zeros(2, 3, 2, dtype=F64), mu, mu, mat)
    with pytest.raises((ValueError, RuntimeError), match=r"kirchhoff_stress_backward"):
        torch.ops.mpmtorch.kirchhoff_stress_backward(torch.ones(2, 2, 2, dtype=F64), F, mu, mu, mat)
