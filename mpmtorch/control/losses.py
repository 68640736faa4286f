"""Losses of the spacetime control problem, each a callable ``State -> scalar`` with a weight.

  GridMassLoss      sum_i 1/2 w_i (m_i - m^_i)^2: m the mass-only P2G of the particles on the target grid (which may
                    be finer than the simulation grid, report §6.2), m^ the same P2G of a target point cloud, and the
                    penalty grid w_i = penalty where the target mass is zero, 1 elsewhere.
  PositionLoss      sum_p 1/2 |x_p - x^_p|^2 for a one-to-one target point cloud.
  VelocityPenalty   sum_p 1/2 m_p |v_p|^2 of the final state (report §6.3: arrive at rest).
  DeformationPenalty sum_p 1/2 |F_p - I|^2 of the final state (report §6.3: arrive unstrained).
  DensityLoss       the grid-mass loss of normalized masses m_i / sum m against m^_i / sum m^ (report §6.6: with a
                    mass control the body's total mass may change, and a target may weigh some regions more).
  OTPositionLoss    sum_p 1/2 |x_p - y_p|^2 with y_p the optimal-transport match of particle p in a target point cloud
                    of any size (report §6.1), re-matched every k iterations if asked.
  ColorGridLoss     sum_i,k 1/2 (c_ik - c^_ik)^2 with c_ik the P2G of colour-weighted mass (report §6.5).

A term's ``mass`` may be a tensor [N] or a callable returning one (a mass control's current masses, §6.6).

``CompositeLoss`` adds weighted terms and returns the total and each term, so a loss that is not requested costs
nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence, Union

import torch

from ..physics.grid import Grid
from ..ops.functions import p2g_mass
from ..physics.particles import State

# Target nodes with less mass than this fraction of the largest target node mass count as empty (penalty grid).
EMPTY_TARGET_FRACTION = 1e-8
# OTPositionLoss method="auto" solves exactly (network simplex, O(n^3) worst case) up to this many points per side,
# entropic (Sinkhorn) above.
OT_EXACT_MAX_POINTS = 2000
OT_METHODS = ("auto", "emd", "sinkhorn")

MassLike = Union[torch.Tensor, Callable[[], torch.Tensor]]


def _mass_of(mass: MassLike) -> torch.Tensor:
    """The masses [N] of a term: a tensor, or the value of a callable (e.g. ``MassControl.final_mass``)."""
    return mass() if callable(mass) else mass


def _check_masses(what: str, mass: torch.Tensor) -> None:
    if not bool(torch.isfinite(mass).all()) or not bool((mass > 0).all()):
        raise ValueError(f"{what}: masses must be positive and finite (min {float(mass.min()):.3g})")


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
        _check_masses(type(self).__name__ + " target_mass", target_mass)
        self.target = p2g_mass(target_x.contiguous(), target_mass.contiguous(), grid.origin, grid.dx, grid.res, order,
                               backend=backend).detach()
        empty = self.target <= EMPTY_TARGET_FRACTION * float(self.target.max())
        self.weight = torch.where(empty, torch.full_like(self.target, float(penalty)), torch.ones_like(self.target))
        self.target_empty = empty
        norm = float(0.5 * (self.target * self.target).sum())
        if normalize and not (norm > 0 and norm < float("inf")):
            raise ValueError(f"GridMassLoss: cannot normalize by the target's sum of squared grid masses, which is "
                             f"{norm:.3g} (largest target node mass {float(self.target.max()):.3g}); the target is "
                             f"empty or its masses under/overflow (a density far from 1?); pass normalize=False")
        self.scale = 1.0 / norm if normalize else 1.0

    def grid_mass(self, x: torch.Tensor) -> torch.Tensor:
        g = self.grid
        return p2g_mass(x, _mass_of(self.mass), g.origin, g.dx, g.res, self.order, backend=self.backend)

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
        return 0.5 * (_mass_of(self.mass) * state.v.square().sum(-1)).sum()


class DeformationPenalty:
    """sum_p 1/2 |F_p - I|_F^2 of the final state."""

    name = "deformation"

    def __call__(self, state: State) -> torch.Tensor:
        eye = torch.eye(state.F.shape[1], dtype=state.F.dtype, device=state.F.device)
        return 0.5 * (state.F - eye).square().sum()


class DensityLoss(GridMassLoss):
    """sum_i 1/2 w_i (m_i / sum m - m^_i / sum m^)^2, over sum_i 1/2 (m^_i / sum m^)^2 if ``normalize``.

    The grid-mass loss of mass *distributions*: it asks the body to put a fraction of its mass where the target puts
    that fraction of its own, whatever either weighs in total (a mass control that does not conserve the total, a
    target whose masses are weights, e.g. a picture's darkness). Same arguments as :class:`GridMassLoss`."""

    name = "density"

    def __init__(self, target_x: torch.Tensor, target_mass: torch.Tensor, grid: Grid, mass: MassLike,
                 penalty: float = 1.0, order: int = 2, backend: str = "compiled", normalize: bool = True):
        super().__init__(target_x, target_mass, grid, mass, penalty, order, backend, normalize=False)
        self.target = self.target / self.target.sum()
        self.scale = 1.0 / float(0.5 * (self.target * self.target).sum()) if normalize else 1.0

    def __call__(self, state: State) -> torch.Tensor:
        m = self.grid_mass(state.x)
        diff = m / m.sum() - self.target
        return (0.5 * self.scale) * (self.weight * diff * diff).sum()


def ot_coupling(x: torch.Tensor, a: torch.Tensor, y: torch.Tensor, b: torch.Tensor, method: str = "auto",
                reg: float = 0.01, exact_max: int = OT_EXACT_MAX_POINTS, num_iter: int = 1000) -> torch.Tensor:
    """The optimal-transport plan [N, M] between points x [N, 2] with weights a [N] and y [M, 2] with weights b [M]
    (each normalized to sum 1) for the squared-distance cost, by POT: ``ot.emd`` (exact) or ``ot.sinkhorn``
    (entropic, ``reg`` relative to the mean cost). method="auto": exact up to ``exact_max`` points per side."""
    if method not in OT_METHODS:
        raise ValueError(f"ot_coupling: method must be one of {OT_METHODS}, got {method!r}")
    if not reg > 0:
        raise ValueError(f"ot_coupling: reg must be positive, got {reg}")
    try:
        import ot
    except ImportError:
        raise ImportError("OTPositionLoss needs POT (pip install pot); it is an optional dependency of mpmtorch "
                          "(pip install mpmtorch[ot])") from None
    if method == "auto":
        method = "emd" if max(x.shape[0], y.shape[0]) <= exact_max else "sinkhorn"
    xs, ys = x.detach().cpu().double().numpy(), y.detach().cpu().double().numpy()
    wa = (a / a.sum()).detach().cpu().double().numpy()
    wb = (b / b.sum()).detach().cpu().double().numpy()
    cost = ot.dist(xs, ys)  # squared Euclidean [N, M]
    if method == "emd":
        plan = ot.emd(wa, wb, cost, numItermax=max(100000, 50 * (len(wa) + len(wb))))
    else:
        scale = float(cost.mean()) or 1.0
        plan = ot.sinkhorn(wa, wb, cost / scale, reg, numItermax=num_iter, method="sinkhorn_log")
    return torch.as_tensor(plan, dtype=x.dtype, device=x.device)


class OTPositionLoss:
    """sum_p 1/2 |x_p - y_p|^2 against a target point cloud y^ [M, 2] of any size M, matched by optimal transport.

    The match of particle p is the barycentre of its share of the transport plan P [N, M] (masses as marginals):
    y_p = sum_j P_pj y^_j / sum_j P_pj, a target point itself for the exact plan of equal counts and weights. The
    plan is computed from ``body_x`` (the body as it starts) and, with ``rematch_every = k > 0``, recomputed from
    the final state every k solver iterations (:meth:`on_iteration`); between matchings the matches are constants.
    A re-match changes the loss function itself: a solver's record of earlier losses (Algorithm 1's relative-decrease
    stop, JointOptimizer's best iterate) compares values of different matchings across it.

    Args:
        target_x: [M, 2] target points; target_mass: [M] their weights. body_x: [N, 2] the particles' positions
            the first match is computed from; mass: [N] the particles' weights (a tensor or a callable).
        method: "emd" (exact, ``ot.emd``), "sinkhorn" (entropic, ``ot.sinkhorn`` in the log domain), "auto" (exact
            up to ``exact_max`` points per side). reg: the entropic regularization, relative to the mean squared
            distance. rematch_every: re-match every that many iterations (0: once at the start).
    """

    name = "ot_position"

    def __init__(self, target_x: torch.Tensor, target_mass: torch.Tensor, body_x: torch.Tensor, mass: MassLike,
                 method: str = "auto", reg: float = 0.01, rematch_every: int = 0,
                 exact_max: int = OT_EXACT_MAX_POINTS):
        if method not in OT_METHODS:
            raise ValueError(f"OTPositionLoss: method must be one of {OT_METHODS}, got {method!r}")
        if not reg > 0:
            raise ValueError(f"OTPositionLoss: reg must be positive, got {reg}")
        if rematch_every < 0:
            raise ValueError(f"OTPositionLoss: rematch_every must be >= 0, got {rematch_every}")
        if target_x.dim() != 2 or target_x.shape[1] != 2 or target_x.shape[0] == 0:
            raise ValueError(f"OTPositionLoss: target_x must be a non-empty [M, 2] tensor, got {list(target_x.shape)}")
        _check_masses("OTPositionLoss target_mass", target_mass)
        self.target_x, self.target_mass = target_x.detach(), target_mass.detach()
        self.mass, self.method, self.reg = mass, method, float(reg)
        self.rematch_every, self.exact_max = int(rematch_every), int(exact_max)
        self.matches = 0
        self.match(body_x)

    def match(self, x: torch.Tensor) -> None:
        """(Re)compute the matched target y [N, 2] of particles at x [N, 2]."""
        a = _mass_of(self.mass).detach()
        _check_masses("OTPositionLoss mass", a)
        plan = ot_coupling(x.detach(), a, self.target_x, self.target_mass, self.method, self.reg, self.exact_max)
        row = plan.sum(1, keepdim=True)
        if not bool(torch.isfinite(plan).all()) or not bool((row > 0).all()):
            raise ValueError("OTPositionLoss: the transport plan leaves particles unmatched (Sinkhorn underflow); "
                             "raise reg or use method='emd'")
        self.matched = (plan @ self.target_x.to(plan.dtype)) / row  # [N, 2]
        self.matches += 1

    def on_iteration(self, iteration: int, state: State) -> bool:
        """Called by the app after solver iteration ``iteration`` (1-based) with the final state: re-match every
        ``rematch_every`` iterations. Returns whether it re-matched."""
        if self.rematch_every and iteration % self.rematch_every == 0:
            self.match(state.x)
            return True
        return False

    def __call__(self, state: State) -> torch.Tensor:
        if state.x.shape != self.matched.shape:
            raise ValueError(f"OTPositionLoss: matched {self.matched.shape[0]} particles, the state has "
                             f"{state.x.shape[0]}")
        return 0.5 * (state.x - self.matched.to(state.x.dtype)).square().sum()


class ColorGridLoss:
    """sum_{i,k} 1/2 w_i (c_ik - c^_ik)^2 over sum 1/2 c^^2: the P2G of colour-weighted mass, c_ik = sum_p w_ip m_p
    color_pk for the three channels k, against the same of the target points' colours (report §6.5, a painting whose
    paint moves to form another painting). Colours are paint: RGB in [0, 1] with white (1, 1, 1) the paper, so
    a channel carries ``1 - color`` (ink) and white paint weighs nothing. Use it beside the grid-mass loss (which
    puts the mass where the target is; this term sorts the colours within it).

    Args: target_x [M, 2], target_mass [M], target_color [M, 3]; grid; mass [N] (tensor or callable); color [N, 3]
    of the particles (Particles.color); penalty: weight of nodes where the target holds no ink; order, backend.
    """

    name = "color"

    def __init__(self, target_x: torch.Tensor, target_mass: torch.Tensor, target_color: Optional[torch.Tensor],
                 grid: Grid, mass: MassLike, color: Optional[torch.Tensor], penalty: float = 1.0, order: int = 2,
                 backend: str = "compiled"):
        if color is None:
            raise ValueError("ColorGridLoss: the particles carry no colour (Particles.color is None); sample it from "
                             "the body's picture (scene.color=true with an image body)")
        if target_color is None:
            raise ValueError("ColorGridLoss: the target has no colours; use an image target")
        for what, c, n in (("color", color, None), ("target_color", target_color, target_x.shape[0])):
            if c.dim() != 2 or c.shape[1] != 3 or (n is not None and c.shape[0] != n):
                raise ValueError(f"ColorGridLoss: {what} must be [{n or 'N'}, 3], got {list(c.shape)}")
            if not bool(((c >= 0) & (c <= 1)).all()):
                raise ValueError(f"ColorGridLoss: {what} must lie in [0, 1]")
        if penalty < 0:
            raise ValueError(f"ColorGridLoss: penalty must be >= 0, got {penalty}")
        self.grid, self.order, self.backend, self.mass = grid, order, backend, mass
        self.ink = (1.0 - color).detach()  # [N, 3]
        target_ink = 1.0 - target_color.detach()
        if float(target_ink.max()) <= 0.0:
            raise ValueError("ColorGridLoss: the target picture is all white (no paint anywhere); nothing to match")
        self.target = torch.stack([self._p2g(target_x.contiguous(), (target_mass * target_ink[:, k]).contiguous())
                                   for k in range(3)])  # [3, *res]
        total = self.target.sum(0)
        empty = total <= EMPTY_TARGET_FRACTION * float(total.max())
        self.weight = torch.where(empty, torch.full_like(total, float(penalty)), torch.ones_like(total))
        self.scale = 1.0 / float(0.5 * (self.target * self.target).sum())

    def _p2g(self, x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        g = self.grid
        return p2g_mass(x, m, g.origin, g.dx, g.res, self.order, backend=self.backend)

    def color_grid(self, x: torch.Tensor) -> torch.Tensor:
        """[3, *res] ink-weighted mass of the particles at x [N, 2]."""
        m = _mass_of(self.mass)
        return torch.stack([self._p2g(x, (m * self.ink[:, k].to(m.dtype)).contiguous()) for k in range(3)])

    def __call__(self, state: State) -> torch.Tensor:
        diff = self.color_grid(state.x) - self.target
        return (0.5 * self.scale) * (self.weight * diff * diff).sum()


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

    @property
    def tracks_iterations(self) -> bool:
        """Whether a term wants :meth:`on_iteration` (the caller then rolls out the final state for it)."""
        return any(callable(getattr(t.loss, "on_iteration", None)) for t in self.terms)

    def on_iteration(self, iteration: int, state: State) -> list[str]:
        """Pass the end of a solver iteration to the terms that track it (e.g. OTPositionLoss re-matching); returns
        the names of the terms that changed."""
        return [t.loss.name for t in self.terms
                if callable(getattr(t.loss, "on_iteration", None)) and t.loss.on_iteration(iteration, state)]

    def term(self, name: str) -> Optional[object]:
        for t in self.terms:
            if t.loss.name == name:
                return t.loss
        return None
