"""Batches of independent scenes: B scenes of one simulator, simulated and differentiated in one call per step.

Each scene has its own particles (positions, velocities, F, masses, E and nu per particle, material ids into the
simulator's materials list) and its own controls; the scenes never interact. They share the simulator's scene
constants: grid (res, dx, origin), dt, gravity, drag, walls, order, out-of-domain policy and one grid-mass threshold.

Layout (why it needs no new kernel): scene b's grid is laid at rows [b r0, (b + 1) r0) of one grid of
res (B r0, r1, ...) along axis 0, and its particles are shifted by b r0 dx along that axis. Node sets are disjoint as
long as every stencil stays inside its own tile, which a single-scene run already requires of its own grid; the
substep op's ``tiles`` argument (csrc/include/mpmtorch/grid_update.h, advect.h) puts each scene's walls and position
clamp at its own faces and refuses a stencil that crosses a tile face. So a step of B scenes is one stress call and
one substep call over B N particles and B times the nodes: the arithmetic grows with B, the per-step overhead
(Python, dispatch, autograd nodes, thread start-up) is paid once.

Why tiles and not a scene index per particle: with an index, every kernel (stencil build, strip schedule, touched
grid rows, the CUDA sort) would have to learn per-scene grid regions; tiles are an ordinary grid to all of them, and
only the grid update (walls) and the clamp need the tile period.

Results agree with one-at-a-time runs to round-off (the shifted positions round differently in the last bits), and
so do gradients: tests/test_batched.py checks 1e-12 in float64, walls and clamps included. The default mass
threshold is 1e-9 x the mean particle mass over the whole batch (one value for all scenes); pass the simulator a
``mass_threshold`` to make a batched run and one-at-a-time runs use the same one.

Example::

    sim = mpmtorch.Simulator(mpmtorch.Grid.square(32), dt=2e-4, gravity=(0, -9.8))
    batch = mpmtorch.BatchedScenes(sim)
    finals = batch(scenes, steps=100, controls=[FControl.every(10, 100, p.n) for p in scenes])  # list of States
    sum(f.x.square().sum() for f in finals).backward()
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import torch
from torch import nn

from .grid import Grid
from .particles import Particles, State
from ..ops.stencil import margins
from .simulator import Rollout, Simulator


class _TiledSimulator(Simulator):
    """The simulator of a batch: the scenes' grids back to back along axis 0, errors naming scene and particle."""

    scene_starts: tuple[int, ...] = (0,)

    def describe_particle(self, p: int) -> str:
        b = max(i for i, s in enumerate(self.scene_starts) if s <= p)
        return f"scene {b}'s particle {p - self.scene_starts[b]}"


@dataclass
class BatchedRollout:
    """A batched rollout: ``finals[b]`` is scene b's final State in its own coordinates; ``states[t][b]`` the kept
    start-of-step states; ``rollout`` the run of the tiled grid itself (its frames are in the tiled coordinates)."""

    finals: list
    states: dict = field(default_factory=dict)
    rollout: Optional[Rollout] = None


class BatchedScenes(nn.Module):
    """B independent scenes of ``sim`` in one call: ``batch(scenes, steps, controls)`` -> list of final States.

    scenes: a list of Particles (2D or 3D, the simulator's dimension, one dtype and device), one per scene, each
        inside the simulator's grid (the region where its stencil fits, as for a single scene).
    controls: None, one control per scene (a list of B controls of one kind, each over its scene's particles; the
        kinds in mpmtorch.control concatenate), or one control over the batch's concatenated particles (scene order).
    The simulator's parameters (e.g. a torch material's network) are this module's; its scene constants are read
    at every call, so changing the simulator changes the batch.
    """

    def __init__(self, sim: Simulator):
        super().__init__()
        if not isinstance(sim, Simulator):
            raise TypeError(f"BatchedScenes: sim must be a mpmtorch.Simulator, got {type(sim).__name__}")
        self.sim = sim
        self._tiled_cache: dict = {}

    # ------------------------------------------------------------------------------------------------ layout

    def tiled(self, B: int) -> _TiledSimulator:
        """The simulator of B scenes: grid res (B r0, r1, ...), tiles = B, the same materials and constants."""
        sim = self.sim
        key = (B, repr(sim.get_extra_state()), sim.backend, sim.check_finite, sim.check_every, sim.dt_policy,
               tuple(id(m) for m in sim.materials))
        tiled = self._tiled_cache.get(key)
        if tiled is None:
            g = sim.grid
            grid = Grid(res=(B * g.res[0], *g.res[1:]), dx=g.dx, origin=g.origin)
            tiled = _TiledSimulator(grid, list(sim.materials), dt=sim.dt, gravity=sim.gravity, drag=sim.drag,
                                    walls=sim.walls, order=sim.order, out_of_domain=sim.out_of_domain,
                                    backend=sim.backend, check_finite=sim.check_finite, dt_policy=sim.dt_policy,
                                    mass_threshold=sim.mass_threshold, min_J=sim.min_J, check_every=sim.check_every)
            tiled._tiles = B
            self._tiled_cache = {key: tiled}  # the last layout only: a batch size is usually fixed
        return tiled

    def shifts(self, B: int, like: torch.Tensor) -> torch.Tensor:
        """[B, D] offsets of the scenes in the tiled grid (b r0 dx along axis 0), in like's dtype and device."""
        g = self.sim.grid
        out = like.new_zeros(B, g.dim)
        out[:, 0] = torch.arange(B, dtype=like.dtype, device=like.device) * (g.res[0] * g.dx)
        return out

    def _check_scenes(self, scenes: Sequence[Particles]) -> None:
        if isinstance(scenes, Particles) or not isinstance(scenes, (list, tuple)) or not scenes:
            raise TypeError("BatchedScenes: scenes must be a non-empty list of mpmtorch Particles, one per scene")
        D = self.sim.grid.dim
        first = scenes[0]
        for b, p in enumerate(scenes):
            if not isinstance(p, Particles):
                raise TypeError(f"BatchedScenes: scene {b} is a {type(p).__name__}, not mpmtorch Particles")
            if p.n == 0:
                raise ValueError(f"BatchedScenes: scene {b} has no particles; every scene needs at least one")
            if p.x.dim() != 2 or p.x.shape[1] != D:
                raise ValueError(f"BatchedScenes: scene {b}'s particles.x must be [N, {D}] on this {D}D grid, got "
                                 f"{list(p.x.shape)}")
            if p.dtype != first.dtype or p.x.device != first.x.device:
                raise ValueError(f"BatchedScenes: scene {b} is {p.dtype} on {p.x.device}, scene 0 {first.dtype} on "
                                 f"{first.x.device}; every scene needs the same dtype and device")

    def _check_inside(self, tiled: _TiledSimulator, x: torch.Tensor) -> None:
        """Every scene's start positions inside its own grid (one host read), named by scene and particle."""
        lo, hi = tiled._domain(x.detach())
        bad = ~((x.detach() >= lo) & (x.detach() < hi)).all(dim=1)
        if bool(bad.any()):
            p = int(torch.nonzero(bad)[0])
            lo_m, hi_m = margins(tiled.order)
            local = tuple((x[p] - tiled._scene_shift[p].to(x.dtype)).tolist())
            raise ValueError(f"BatchedScenes: {tiled.describe_particle(p)} starts outside its grid, at x = "
                             f"{local} in its scene's coordinates (its stencil must fit: {lo_m:g} <= (x - origin) / dx < res - {hi_m:g} on every axis); "
                             f"every scene's particles must lie inside the simulator's grid")

    def combine(self, scenes: Sequence[Particles]) -> tuple[Particles, torch.Tensor, tuple[int, ...]]:
        """(particles of the tiled grid, shift [N, D] of every particle, the scenes' start indices)."""
        self._check_scenes(scenes)
        B = len(scenes)
        shifts = self.shifts(B, scenes[0].x)
        sizes = [p.n for p in scenes]
        shift = torch.repeat_interleave(shifts, torch.tensor(sizes, device=shifts.device), dim=0)
        starts = tuple(int(s) for s in torch.tensor([0] + sizes[:-1]).cumsum(0))
        return _cat_particles(scenes, shift), shift, starts

    def _combine_states(self, tiled: Simulator, states: Sequence[State], shift: torch.Tensor,
                        particles: Particles) -> State:
        if len(states) != len(tiled.scene_starts):
            raise ValueError(f"BatchedScenes: states must hold one State per scene ({len(tiled.scene_starts)}), got "
                             f"{len(states)}")
        names = sorted({k for s in states for k in s.plastic})
        plastic = {}
        for name in names:
            owner = next((m for m in tiled.materials if name in m.plastic_state), None)
            if owner is None:
                raise ValueError(f"BatchedScenes: no material of the simulator carries the plastic state {name!r}")
            plastic[name] = torch.cat([s.plastic[name] if name in s.plastic else
                                       owner.initial_plastic(name, s.n, s.x.dtype, s.x.device) for s in states])
        cat = lambda key: torch.cat([getattr(s, key) for s in states]).contiguous()  # noqa: E731
        return State((cat("x") + shift).contiguous(), cat("v"), cat("C"), cat("F"), plastic=plastic)

    def split(self, state: State, starts: Sequence[int], shift: torch.Tensor) -> list[State]:
        """A tiled State as one State per scene, in the scenes' own coordinates (differentiable)."""
        bounds = list(starts) + [state.n]
        out = []
        for b in range(len(starts)):
            s, e = bounds[b], bounds[b + 1]
            out.append(State(state.x[s:e] - shift[s:e], state.v[s:e], state.C[s:e], state.F[s:e],
                             plastic={k: t[s:e] for k, t in state.plastic.items()}))
        return out

    # ------------------------------------------------------------------------------------------------ runs

    def rollout(self, scenes: Sequence[Particles], steps: int, controls=None,
                states: Optional[Sequence[State]] = None, **options) -> BatchedRollout:
        """Run ``steps`` steps of every scene at once. ``states``: one State per scene to continue from (default:
        each scene's initial state). ``options`` as in Simulator.rollout (start_step, checkpoint_every, keep,
        record_every, on_step; on_step sees the tiled state)."""
        B = len(scenes) if isinstance(scenes, (list, tuple)) else 0
        particles, shift, starts = self.combine(scenes)
        tiled = self.tiled(B)
        tiled.scene_starts = starts
        tiled._scene_shift = shift.detach()
        state = None
        if states is not None:
            state = self._combine_states(tiled, states, shift, particles)
        self._check_inside(tiled, particles.x if state is None else state.x)
        merged = _merge_controls(controls, scenes)
        run = tiled.rollout(particles, steps, merged, state=state, **options)
        return BatchedRollout(finals=self.split(run.final, starts, shift),
                              states={t: self.split(s, starts, shift) for t, s in run.states.items()}, rollout=run)

    def forward(self, scenes: Sequence[Particles], steps: int, controls=None, **options) -> list:
        """The final State of every scene after ``steps`` steps (see :meth:`rollout`)."""
        return self.rollout(scenes, steps, controls, **options).finals


def _cat_particles(scenes: Sequence[Particles], shift: torch.Tensor) -> Particles:
    """The scenes' particles as one set, positions shifted into their tiles: one cat per field (differentiable).
    Optional fields (v, F, C, color) take their defaults where a scene lacks them."""
    D = scenes[0].x.shape[1]

    def field(name, default):
        parts = [getattr(p, name) for p in scenes]
        if all(t is None for t in parts):
            return None
        return torch.cat([default(p) if t is None else t for p, t in zip(scenes, parts)]).contiguous()

    eye = lambda p: torch.eye(D, dtype=p.dtype, device=p.x.device).expand(p.n, D, D)  # noqa: E731
    return Particles(
        x=(torch.cat([p.x for p in scenes]) + shift).contiguous(),
        mass=field("mass", None), vol=field("vol", None), E=field("E", None), nu=field("nu", None),
        material=field("material", None),
        v=field("v", lambda p: torch.zeros_like(p.x)), F=field("F", eye),
        C=field("C", lambda p: p.x.new_zeros(p.n, D, D)), color=field("color", lambda p: p.x.new_ones(p.n, 3)))


def _merge_controls(controls, scenes: Sequence[Particles]):
    """One control over the batch's concatenated particles from one control per scene (or the control given)."""
    if controls is None or not isinstance(controls, (list, tuple)):
        return controls
    B = len(scenes)
    if len(controls) != B:
        raise ValueError(f"BatchedScenes: controls must be None, one control over all {B} scenes' particles, or a "
                         f"list of {B} controls (one per scene), got a list of {len(controls)}")
    if all(c is None for c in controls):
        return None
    if any(c is None for c in controls):
        raise ValueError("BatchedScenes: give every scene a control (a neutral one where a scene is not controlled) "
                         "or none at all")
    kinds = {type(c) for c in controls}
    if len(kinds) != 1:
        raise TypeError(f"BatchedScenes: the scenes' controls must be of one kind, got "
                        f"{sorted(k.__name__ for k in kinds)}")
    concatenate = getattr(type(controls[0]), "concatenate", None)
    if concatenate is None:
        raise TypeError(f"BatchedScenes: {type(controls[0]).__name__} has no concatenate(controls, sizes); give one "
                        f"control over the batch's concatenated particles instead")
    return concatenate(list(controls), [p.n for p in scenes])
