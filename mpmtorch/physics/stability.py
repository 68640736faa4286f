"""Stability guards: a CFL time step, and the errors a rollout raises instead of letting bad values flow on."""

from __future__ import annotations

import warnings
from typing import Optional

import torch

from .materials import lame_parameters

DEFAULT_CFL = 0.5


class StabilityWarning(UserWarning):
    """dt exceeds the CFL estimate (dt_policy='warn')."""


class SimulationError(ValueError):
    """A rollout stopped at ``step``; ``last_good_state`` is the state before that step (detached copy or None)."""

    def __init__(self, message: str, step: int, quantity: str, last_good_state=None):
        super().__init__(message)
        self.step = step
        self.quantity = quantity
        self.last_good_state = last_good_state


class NonFiniteError(SimulationError):
    """A step produced NaN or inf in ``quantity`` (velocity, affine velocity C, deformation gradient F, stress)."""


class OutOfDomainError(SimulationError):
    """A particle left the grid with out_of_domain='error'."""


def cfl_dt(E: torch.Tensor, nu: torch.Tensor, density: torch.Tensor, dx: float, v: Optional[torch.Tensor] = None,
           cfl: float = DEFAULT_CFL) -> float:
    """A stable time step: cfl * dx / (c + max |v|), c = sqrt((lam + 2 mu) / rho) the largest elastic wave speed.

    E, nu, density: [N] or scalars (Pa, -, mass per volume); dx: grid spacing; v: [N, D] current velocities.
    """
    E, nu, density = (torch.as_tensor(t, dtype=torch.float64) for t in (E, nu, density))
    if E.numel() == 0 or nu.numel() == 0 or density.numel() == 0:
        raise ValueError("cfl_dt: E, nu and density are empty (N = 0 particles); a time step needs at least one")
    mu, lam = lame_parameters(E, nu)
    c = torch.sqrt((lam + 2.0 * mu) / density).max()
    vmax = 0.0 if v is None or v.numel() == 0 else float(v.detach().norm(dim=-1).max())
    speed = float(c) + vmax
    if not speed > 0:
        return float("inf")
    return cfl * dx / speed


def check_dt(dt: float, limit: float, policy: str) -> None:
    """Report a dt above the CFL estimate: policy 'warn' (StabilityWarning), 'error' (ValueError) or 'ignore'."""
    if dt <= limit or policy == "ignore":
        return
    msg = (f"dt = {dt:.3g} s exceeds the CFL limit dx / (c + |v|max) = {limit:.3g} s of this scene (c the elastic wave "
           f"speed); the rollout may blow up. Lower dt (Simulator.stable_dt or mpmtorch.cfl_dt give a stable value), "
           f"or set dt_policy='ignore'.")
    if policy == "error":
        raise ValueError(msg)
    if policy == "warn":
        warnings.warn(msg, StabilityWarning, stacklevel=3)
        return
    raise ValueError(f"dt_policy must be 'warn', 'error' or 'ignore', got {policy!r}")
