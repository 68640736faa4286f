"""St. Venant-Kirchhoff elasticity, a material written in torch: the worked example of README "Extending mpmtorch".

Green strain E = (F^T F - I) / 2, energy density psi = mu |E|_F^2 + lam/2 tr(E)^2, second Piola-Kirchhoff stress
S = 2 mu E + lam tr(E) I, first Piola-Kirchhoff P = F S and Kirchhoff stress tau = P F^T = F S F^T.

Defined for every F (also J <= 0), but StVK softens under strong compression (its energy has a maximum as a stretch
goes to 0 and does not grow under inversion), so a crushed body may not recover: use it for moderate strains. Its
stress runs in torch (autograd gives the backward); mu, lam [n] come from the particles' E, nu.
"""

from __future__ import annotations

import torch

from .materials import Material


def _green_strain(F: torch.Tensor) -> torch.Tensor:
    eye = torch.eye(F.shape[-1], dtype=F.dtype, device=F.device)
    return 0.5 * (F.transpose(1, 2) @ F - eye)


class StVenantKirchhoff(Material):
    """tau = F (2 mu E + lam tr(E) I) F^T with the Green strain E = (F^T F - I) / 2."""

    config_name = "stvk"  # the option name of mpmtorch/configs/material/stvk.yaml

    def stress(self, F: torch.Tensor, mu: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
        """Kirchhoff stress [n, 2, 2] of F [n, 2, 2] with Lame parameters mu, lam [n] (Pa)."""
        E = _green_strain(F)
        eye = torch.eye(F.shape[-1], dtype=F.dtype, device=F.device)
        trace = E.diagonal(dim1=1, dim2=2).sum(-1)
        S = 2.0 * mu[:, None, None] * E + (lam * trace)[:, None, None] * eye
        return F @ S @ F.transpose(1, 2)

    def energy(self, F: torch.Tensor, mu: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
        """Energy density psi [n] (per unit rest volume) of F [n, 2, 2]."""
        E = _green_strain(F)
        trace = E.diagonal(dim1=1, dim2=2).sum(-1)
        return mu * E.square().sum((1, 2)) + 0.5 * lam * trace * trace
