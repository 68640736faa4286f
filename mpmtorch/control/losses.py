"""Losses of the spacetime control problem, each a callable ``State -> scalar`` with a weight.

  GridMassLoss      sum_i 1/2 w_i (m_i - m^_i)^2: m the mass-only P2G of the particles on the target grid (which may
                    be finer than the simulation grid, report §6.2), m^ the same P2G of a target point cloud, and the
                    penalty grid w_i = penalty where the target mass is zero, 1 elsewhere.
  PositionLoss      sum_p 1/2 |x_p - x^_p|^2 for a one-to-one target point cloud.
  VelocityPenalty   sum_p 1/2 m_p |v_p|^2 of the final state (report §6.3: arrive at rest).
  DeformationPenalty sum_p 1/2 |F_p - I|^2 of the final state (report §6.3: arrive unstrained).

``CompositeLoss`` adds weighted terms and returns the total and each term, so a loss that is not requested costs
nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import torch

from ..physics.grid import Grid
from ..ops.functions import p2g_mass
from ..physics.particles import State

# Target nodes with less mass than this fraction of the largest target node mass count as empty (penalty grid).
EMPTY_TARGET_FRACTION = 1e-8


class GridMassLoss:
    """Grid-mass loss against a target point cloud.

    Args:
        target_x: [M, D] target positions (D = grid.dim); target_mass: [M] target particle masses.
        grid: the Grid the masses are compared on (often the simulation grid refined by an integer factor).
        mass: [N] masses of the simulated particles.
        penalty: weight on nodes where the target mass is zero (1 = no penalty grid).
        order: B-spline order of the mass transfer. backend: op backend.
        normalize: divide by sum_i 1/2 m^_i^2, so the loss starts near 1 whatever the masses' units (the optimizers'
            tolerances and step sizes then carry over between scenes); False gives the report's raw sum.
    """

    name = "grid_mass"

    def __init__(self, target_x: torch.Tensor, target_mass: torch.Tensor, grid: Grid, mass: torch.Tensor,
                 penalty: float = 1.0, order: int = 2, backend: str = "compiled", normalize: bool = True):
        if penalty < 0:
            raise ValueError(f"GridMassLoss: penalty must be >= 0, got {penalty}")
        self.grid, self.order, self.backend = grid, order, backend
        self.mass = mass
        self.target = p2g_mass(target_x.contiguous(), target_mass.contiguous(), grid.origin, grid.dx, grid.res, order,
                               backend=backend).detach()
        empty = self.target <= EMPTY_TARGET_FRACTION * float(self.target.max())
        self.weight = torch.where(empty, torch.full_like(self.target, float(penalty)), torch.ones_like(self.target))
        self.target_empty = empty
        self.scale = 1.0 / float(0.5 * (self.target * self.target).sum()) if normalize else 1.0

    def grid_mass(self, x: torch.Tensor) -> torch.Tensor:
        g = self.grid
        return p2g_mass(x, self.mass, g.origin, g.dx, g.res, self.order, backend=self.backend)

    def __call__(self, state: State) -> torch.Tensor:
        diff = self.grid_mass(state.x) - self.target
        return (0.5 * self.scale) * (self.weight * diff * diff).sum()

    def mass_outside_target(self, state: State) -> float:
        """Fraction of the grid mass that lands on nodes where the target is empty."""
        m = self.grid_mass(state.x.detach())
        total = float(m.sum())
        return float(m[self.target_empty].sum()) / total if total > 0 else 0.0


class PositionLoss:
    """sum_p 1/2 |x_p - x^_p|^2 with x^ [N, D] matched one-to-one to the particles."""

    name = "position"

    def __init__(self, target_x: torch.Tensor):
        self.target = target_x.detach()

    def __call__(self, state: State) -> torch.Tensor:
        if state.x.shape != self.target.shape:
            raise ValueError(f"PositionLoss: the target has {self.target.shape[0]} points but the body has "
                             f"{state.x.shape[0]} particles; a position loss needs a one-to-one target")
        return 0.5 * (state.x - self.target).square().sum()


class VelocityPenalty:
    """sum_p 1/2 m_p |v_p|^2 of the final state."""

    name = "velocity"

    def __init__(self, mass: torch.Tensor):
        self.mass = mass

    def __call__(self, state: State) -> torch.Tensor:
        return 0.5 * (self.mass * state.v.square().sum(-1)).sum()


class DeformationPenalty:
    """sum_p 1/2 |F_p - I|_F^2 of the final state."""

    name = "deformation"

    def __call__(self, state: State) -> torch.Tensor:
        eye = torch.eye(state.F.shape[1], dtype=state.F.dtype, device=state.F.device)
        return 0.5 * (state.F - eye).square().sum()


@dataclass
class WeightedTerm:
    loss: object
    weight: float


class CompositeLoss:
    """A weighted sum of loss terms. Calling it returns (total, {name: unweighted value})."""

    def __init__(self, terms: Sequence[WeightedTerm]):
        terms = [t for t in terms if t.weight != 0.0]
        if not terms:
            raise ValueError("CompositeLoss: at least one loss term needs a non-zero weight")
        names = [t.loss.name for t in terms]
        if len(set(names)) != len(names):
            raise ValueError(f"CompositeLoss: loss terms must be distinct, got {names}")
        self.terms = terms

    def __call__(self, state: State) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        values = {t.loss.name: t.loss(state) for t in self.terms}
        total = sum(t.weight * values[t.loss.name] for t in self.terms)
        return total, values

    def term(self, name: str) -> Optional[object]:
        for t in self.terms:
            if t.loss.name == name:
                return t.loss
        return None
