"""The differentiable MLS-MPM simulator: a scene's constants, one step, and rollouts.

A step reads like mpm88: stress of the current F -> fused substep op (P2G with stress folded into the affine
momentum, grid update with gravity, drag and walls, G2P, x' = x + dt v', F' = (I + dt C') F) -> plastic projection
-> the hooks the materials declare (plastic projection, F reset; see mpmtorch.physics.materials.Material). Controls
act at the start of their step through ``act(step, state, body) -> (state, body)`` (the :class:`StepControl`
protocol; mpmtorch.control defines F and material-parameter controls): the physics layer knows no control kind.

Memory (DESIGN.md): under ``torch.no_grad()`` nothing is kept per step. With gradients, each step keeps only its
particle inputs (x, v, C, F, stress; the plastic state, e.g. Jp, where a used material carries one); the grid is
recomputed inside the backward. ``checkpoint_every=K`` keeps one state per K steps and recomputes the segment in the
backward (O(T/K + K) memory for one extra forward).

As a torch module (DESIGN.md, third user): ``sim(particles, steps)`` is ``sim.rollout(particles, steps).final`` (the
final State); the parameters of torch-defined materials (e.g. a network in a torch-stress material) are
``sim.parameters()``; the scene constants (grid, dt, gravity, drag, walls, order, ...) are the module's extra state,
so ``state_dict()`` / ``load_state_dict()`` and ``copy.deepcopy`` carry them. They stay Python numbers, not tensor
buffers: every one is a non-tensor argument of the ops, so a tensor would cost a host read per use and lose digits
under ``.to(float32)``.
The dtype and device of a rollout are those of its particles (``Particles.to``).

Host reads (a GPU sync, a torch.compile graph break) in a rollout: the checks after a step (finite values where torch
work follows the kernels, ``out_of_domain='error'``, ``min_J``) are read once per step by default, all in one read;
``check_every=K`` reads them once per K steps and ``check_every=0`` once per rollout (a step then has none of its own)
and, when one failed, replays that window step by step to raise the same error, naming the same step.

Example::

    grid = mpmtorch.Grid.square(32)
    body = mpmtorch.Particles.uniform(x, density=1.0, vol_per_particle=grid.dx**2 / 4, E=1e3, nu=0.3)
    sim = mpmtorch.Simulator(grid, [mpmtorch.FixedCorotated()], dt=2e-4, gravity=(0, -9.8))  # sim.stable_dt(body)
    final = sim.rollout(body, steps=100).final
    loss = (final.x - target).square().sum(); loss.backward()
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable, Optional, Protocol, Sequence, runtime_checkable

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from ..ops import reference
from ..ops.extension import require
from .grid import Grid, Wall, Walls
from .materials import FixedCorotated, Material, lame_parameters
from ..ops.errors import NonFiniteInputError, NonFiniteOutputError, OpError, OutOfGridError
from ..ops.functions import BACKENDS, StressFunction, rollout_elastic_with, substep_elastic_with, substep_with
from ..ops.params import SubstepParams
from .particles import Particles, State
from .stability import NonFiniteError, OutOfDomainError, SimulationError, cfl_dt, check_dt
from ..ops.stencil import margins

OUT_OF_DOMAIN = ("clamp", "error")
# The guard reports dt above dx / (c + |v|max) (CFL number 1); stable_dt's default of 0.5 leaves a safety factor.
CFL_LIMIT = 1.0
# The default grid-mass threshold: nodes whose mass is at or below it are treated as empty (no division, v_i = 0).
# A node's mass is a sum of particle masses times products of D one-dimensional B-spline weights, and each 1D weight
# goes to 0 at the edge of its support (quadratic: w = (1.5 - f)^2 / 2), so a node at a stencil's corner can receive
# any small positive mass, far more often in 3D (a product of three small weights) than in 2D. Treating such a node as
# empty is not harmless: the particles that touch it lose w_ip v_i of velocity and the body m_i v_i of momentum. The
# old default, 1e-9 x the mean particle mass, dropped up to 4 nodes a step of a 100-particle ball falling freely on a
# 16^3 grid: a velocity error of 2e-10 and a momentum error of 6e-11 (relative) after 30 steps, where the exact
# answer is reached to round-off (1e-16) without the threshold. The threshold is now eps^2 of the dtype times the mean
# particle mass, so a dropped node changes a particle's velocity by at most eps^2 (m_mean / m_p) |v|: below round-off.
# Its floor, tiny / eps of the dtype, keeps a denormal node mass out of the division (1/m would overflow in the
# backward).
DEFAULT_MASS_THRESHOLD_RATIO = {torch.float32: torch.finfo(torch.float32).eps ** 2,
                                torch.float64: torch.finfo(torch.float64).eps ** 2}


def default_mass_threshold(mean_mass: float, dtype: torch.dtype) -> float:
    """The grid-mass threshold a Simulator uses unless given one (see DEFAULT_MASS_THRESHOLD_RATIO)."""
    info = torch.finfo(dtype)
    return max(DEFAULT_MASS_THRESHOLD_RATIO[dtype] * float(mean_mass), info.tiny / info.eps)



def _det(F: torch.Tensor) -> torch.Tensor:
    """det F [N] of F [N, D, D]; 2D in closed form (exact, as the kernels compute it)."""
    if F.shape[-1] == 2:
        return F[:, 0, 0] * F[:, 1, 1] - F[:, 0, 1] * F[:, 1, 0]
    return torch.linalg.det(F)


# fused_3d_backward_decomposes_once's answer for CPU tensors, once the kernels are loaded.
_cpu_decomposes_once: Optional[bool] = None


def fused_3d_backward_decomposes_once(device: torch.device) -> bool:
    """Whether the fused op's 3D backward on `device` decomposes F once: its stress pass keeps each SIMD block's
    rotation for the stress VJP (csrc/cpu/stress_lanes.h, KeptRotations), which the CPU kernels with lanes do (every
    level but baseline, unless the build has MPMTORCH_IDENTICAL_LEVELS); the baseline level and CUDA decompose F
    again in the VJP. Asked once per step of a 3D rollout with gradients, so the CPU answer is kept once the kernels
    are loaded (their level does not change after that)."""
    global _cpu_decomposes_once
    if device.type != "cpu":
        return False
    if _cpu_decomposes_once is None:
        from ..ops import extension

        level = extension.cpu_kernel_level()
        if level is None:  # not loaded (yet): no lanes to count on
            return False
        try:
            from .. import _build_info
        except ImportError:  # a build without its record
            identical = True
        else:
            identical = bool(getattr(_build_info, "IDENTICAL_LEVELS", False))
        _cpu_decomposes_once = level != "baseline" and not identical
    return _cpu_decomposes_once


@dataclass
class Body:
    """Per-particle constants of one rollout, derived from Particles (mu and lam stay differentiable in E, nu), and
    the particle groups whose materials declare a hook (only groups that have particles)."""

    mass: torch.Tensor  # [N]
    vol: torch.Tensor  # [N]
    mu: torch.Tensor  # [N]
    lam: torch.Tensor  # [N]
    kernel_material: torch.Tensor  # [N] int32 compiled stress id (torch-stress particles: 0 with mu = lam = 0)
    torch_groups: list = field(default_factory=list)  # [(Material, index [n_k] int64)] stress in torch
    harden_groups: list = field(default_factory=list)  # [(Material, index)] materials that declare harden
    project_groups: list = field(default_factory=list)  # ... project
    reset_groups: list = field(default_factory=list)  # ... reset
    plastic_state: dict = field(default_factory=dict)  # name -> the Material whose initial_plastic creates it
    mass_threshold: float = 0.0
    substep_params: Optional[SubstepParams] = None  # the substep op's non-tensor arguments, built once per rollout
    mu_full: Optional[torch.Tensor] = None  # [N] mu and lam before zeroing for torch-stress particles: what
    lam_full: Optional[torch.Tensor] = None  # [N] those materials' own stress functions receive
    applied: dict = field(default_factory=dict)  # control key -> control step whose values this body carries

    @property
    def plastic(self) -> bool:
        return bool(self.plastic_state)

    @property
    def torch_side(self) -> bool:
        """Whether torch work follows the compiled stress or substep (its outputs are checked in torch)."""
        return bool(self.torch_groups or self.project_groups or self.reset_groups)

    def with_lame(self, mu: torch.Tensor, lam: torch.Tensor, applied: Optional[dict] = None) -> "Body":
        """This body with other Lame parameters mu, lam [N] (e.g. from a material-parameter control), ``applied``
        merged into :attr:`applied`. Torch-stress particles keep zero compiled stress."""
        mu_k, lam_k = _kernel_lame(mu, lam, self.torch_groups)
        return replace(self, mu=mu_k.contiguous(), lam=lam_k.contiguous(), mu_full=mu, lam_full=lam,
                       applied={**self.applied, **(applied or {})})

    def with_elasticity(self, E: torch.Tensor, nu: torch.Tensor, applied: Optional[dict] = None) -> "Body":
        """This body with Young's modulus E [N] and Poisson ratio nu [N] (in (-1, 0.5)); see :meth:`with_lame`."""
        mu, lam = lame_parameters(E, nu)
        return self.with_lame(mu, lam, applied)

    def with_mass(self, mass: torch.Tensor, applied: Optional[dict] = None) -> "Body":
        """This body with particle masses ``mass`` [N] (positive; e.g. from a mass control), ``applied`` merged into
        :attr:`applied`. The grid's empty-node threshold stays the body's (absolute) one."""
        return replace(self, mass=mass.contiguous(), applied={**self.applied, **(applied or {})})


def _kernel_lame(mu: torch.Tensor, lam: torch.Tensor, torch_groups: list) -> tuple[torch.Tensor, torch.Tensor]:
    if not torch_groups:
        return mu, lam
    # Torch-stress particles get zero compiled stress; their stress is written in after the kernel call.
    zero = torch.zeros(mu.shape[0], dtype=torch.bool, device=mu.device)
    for _, idx in torch_groups:
        zero[idx] = True
    return torch.where(zero, torch.zeros_like(mu), mu), torch.where(zero, torch.zeros_like(lam), lam)


def _needs_group(m: Material) -> bool:
    """Whether the step needs the index list of a material's particles: torch stress, a hook or plastic state."""
    return (m.kernel_id is None or bool(m.plastic_state)
            or any(m.declares(hook) for hook in ("harden", "project", "reset")))


def _group_plastic(plastic: dict, material: Material, idx: torch.Tensor) -> dict:
    return {name: plastic[name][idx] for name in material.plastic_state}


@runtime_checkable
class StepControl(Protocol):
    """What a rollout needs of a control: act on the state (and the body's constants) at the start of a step.

    Called at the start of every step t of a rollout; returns its inputs unchanged where it does not act. A body
    it changes is carried to the following steps of the rollout. mpmtorch.control.Control implements it."""

    def act(self, step: int, state: State, body: Body) -> tuple[State, Body]: ...


class _ControlChain:
    def __init__(self, controls: Sequence[StepControl]):
        self.controls = list(controls)

    def act(self, step: int, state: State, body: Body) -> tuple[State, Body]:
        for c in self.controls:
            state, body = c.act(step, state, body)
        return state, body


def _control_steps(controls) -> Optional[list]:
    """The steps at which ``controls`` act (a Control's ``steps``; the union over a list), or None where some
    control does not say (then a rollout runs step by step)."""
    if controls is None:
        return []
    if isinstance(controls, _ControlChain):
        steps = []
        for c in controls.controls:
            s = _control_steps(c)
            if s is None:
                return None
            steps += s
        return steps
    steps = getattr(controls, "steps", None)
    if isinstance(steps, (list, tuple)) and all(isinstance(k, int) for k in steps):
        return list(steps)
    return None


def _stretch_end(t: int, end: int, cuts: Sequence[int], record_every: int) -> int:
    """The end of the stretch of steps from t: the first cut (a control or kept step) after t, the next recorded
    frame, or the rollout's end."""
    stop = end
    for k in cuts:
        if k > t:
            stop = min(stop, k)
            break
    if record_every:
        stop = min(stop, (t // record_every + 1) * record_every)
    return stop


def _as_step_control(controls) -> Optional[StepControl]:
    if controls is None:
        return None
    if isinstance(controls, (list, tuple)):
        for c in controls:
            _as_step_control(c)
        return _ControlChain(controls) if controls else None
    if not callable(getattr(controls, "act", None)):
        raise TypeError(f"Simulator.rollout: controls must have act(step, state, body) -> (state, body) (e.g. "
                        f"mpmtorch.FControl) or be a list of such, got {type(controls).__name__}")
    return controls


@dataclass
class Rollout:
    final: State
    states: dict = field(default_factory=dict)  # step -> State at the start of that step (the `keep` steps)
    frames: list = field(default_factory=list)  # detached positions [N, 2] every `record_every` steps
    frame_steps: list = field(default_factory=list)


class Simulator(nn.Module):
    """MLS-MPM on a 2D or 3D grid (the grid's dimension D; particles.x [N, D]). Differentiable w.r.t. initial x, v, C, F, per-particle E and nu, masses, controls and
    the parameters of torch-defined materials.

    Args:
        grid: the Grid. materials: list of Material; a particle's ``material`` indexes it.
        dt: time step (s). gravity: D floats (units/s^2). drag: the authors' velocity damping, v *= 1 - dt drag.
        walls: Walls (default: slip walls 3 nodes thick on every side).
        order: 2 (quadratic, default) or 3 (cubic B-spline).
        out_of_domain: 'clamp' (positions are clamped into the region where the stencil fits; the clamped component
            gets zero gradient) or 'error' (OutOfDomainError naming the step and particle).
        backend: 'compiled' (fused C++ substep with hand-written backward) or 'reference' (pure torch, autograd).
        check_finite: raise NonFiniteError naming the step and quantity when a step produces NaN/inf.
        dt_policy: 'warn' | 'error' | 'ignore' when dt exceeds the CFL estimate at the start of a rollout.
        mass_threshold: absolute grid-mass threshold (nodes at or below it are empty); default eps^2 of the dtype x
            the mean particle mass, at least tiny / eps (see DEFAULT_MASS_THRESHOLD_RATIO for why).
        min_J: if > 0, raise SimulationError when a step leaves a particle with |det F| < min_J. Off by default
            (it costs a reduction per step): fixed-corotated has finite energy at J = 0 and zero Kirchhoff stress as
            F -> 0, so a body driven through J = 0 (a huge control, a crash into a wall) can stay crushed with
            every value finite; this guard names the step instead.
        check_every: when the checks above (check_finite where torch work follows the kernels, out_of_domain='error',
            min_J) are read on the host: 1 (default) after every step, in one read; K > 1 once per K steps; 0 once
            at the end of the rollout. A failed read replays its window step by step, so the error, its step and
            ``last_good_state`` are those of check_every=1 (raised up to K - 1 steps later: ``on_step`` may have
            seen them). With K != 1 a step makes no host read of its own (see :meth:`check_flags`).

    As an nn.Module: ``sim(particles, steps, controls)`` returns the final State (:meth:`forward`);
    ``sim.parameters()`` holds the parameters of nn.Module materials (e.g. the network of a torch-stress material);
    ``state_dict()`` holds them and the scene constants (extra state), and ``load_state_dict`` restores both.
    """

    # Whether the compiled stress runs inside the substep op where the scene allows it (see :meth:`fuses_stress`). A
    # switch for comparisons (tests, benchmarks): both settings give the same bits at the baseline kernel level.
    fuse_stress: bool = True
    # Whether a rollout runs a stretch of steps where nothing in Python acts between them as one multi-step op (see
    # :meth:`batches_steps`). A switch for comparisons: both settings give the same bits (parameter gradients to
    # rounding where a rollout has several stretches).
    batch_steps: bool = True

    def __init__(self, grid: Grid, materials: Sequence[Material] = (), dt: float = 1e-4,
                 gravity: Sequence[float] = (0.0, 0.0), drag: float = 0.0, walls: Optional[Walls] = None,
                 order: int = 2, out_of_domain: str = "clamp", backend: str = "compiled", check_finite: bool = True,
                 dt_policy: str = "warn", mass_threshold: Optional[float] = None, min_J: float = 0.0,
                 check_every: int = 1):
        super().__init__()
        if backend not in BACKENDS:
            raise ValueError(f"Simulator: backend must be one of {BACKENDS}, got {backend!r}")
        if backend == "compiled":
            require("Simulator")
        if dt_policy not in ("warn", "error", "ignore"):
            raise ValueError(f"Simulator: dt_policy must be 'warn', 'error' or 'ignore', got {dt_policy!r}")
        if isinstance(check_every, bool) or not isinstance(check_every, int) or check_every < 0:
            raise ValueError(f"Simulator: check_every must be an int >= 0 (1: after every step, K: every K steps, "
                             f"0: once per rollout), got {check_every!r}")
        materials = list(materials) or [FixedCorotated()]
        for m in materials:
            if not isinstance(m, Material):
                raise TypeError(f"Simulator: materials must be mpmtorch Material objects, got {type(m).__name__}")
        self._set_scene(grid=grid, dt=dt, gravity=gravity, drag=drag,
                        walls=walls if walls is not None else Walls.all("slip", 3), order=order,
                        out_of_domain=out_of_domain, mass_threshold=mass_threshold, min_J=min_J)
        self.materials = nn.ModuleList(materials)
        self.backend = backend
        self.check_finite = check_finite
        self.check_every = check_every
        self.dt_policy = dt_policy
        self._dt_reported = False  # 'warn' reports once per simulator, not once per rollout of an optimization

    def _set_scene(self, grid: Grid, dt: float, gravity: Sequence[float], drag: float, walls: Walls, order: int,
                   out_of_domain: str, mass_threshold: Optional[float], min_J: float) -> None:
        """Validate and set the scene constants (from __init__ and from a loaded state_dict)."""
        if not isinstance(grid, Grid):
            raise TypeError(f"Simulator: grid must be a mpmtorch.Grid, got {type(grid).__name__}")
        if out_of_domain not in OUT_OF_DOMAIN:
            raise ValueError(f"Simulator: out_of_domain must be one of {OUT_OF_DOMAIN}, got {out_of_domain!r}")
        if order not in (2, 3):
            raise ValueError(f"Simulator: order must be 2 (quadratic) or 3 (cubic), got {order!r}")
        if not (dt > 0):
            raise ValueError(f"Simulator: dt must be positive, got {dt}")
        if len(gravity) != grid.dim:
            raise ValueError(f"Simulator: gravity must have {grid.dim} entries (one per axis of the {grid.dim}D grid), "
                             f"got {tuple(gravity)}")
        if drag < 0 or dt * drag >= 1:
            raise ValueError(f"Simulator: drag must satisfy 0 <= dt * drag < 1, got drag {drag} with dt {dt}")
        if not (min_J >= 0):
            raise ValueError(f"Simulator: min_J must be >= 0, got {min_J}")
        if not isinstance(walls, Walls):
            raise TypeError(f"Simulator: walls must be a mpmtorch.Walls, got {type(walls).__name__}")
        self.grid = grid
        self.dt = float(dt)
        self.gravity = tuple(float(g) for g in gravity)
        self.drag = float(drag)
        self.walls = walls
        self.order = int(order)
        self.out_of_domain = out_of_domain
        self.mass_threshold = None if mass_threshold is None else float(mass_threshold)
        self.min_J = float(min_J)
        self._wall_kind, self._wall_band = self.walls.kernel_args(grid.dim)
        self._domain_cache = {}  # (dtype, device) -> (lo [2], hi [2]): the box where a stencil fits
        # Batched scenes (mpmtorch.BatchedScenes sets these on its own tiled simulator): the grid holds `tiles`
        # scenes back to back along axis 0, and _scene_shift [N, D] moves each particle's box to its scene's tile.
        self._tiles = 1
        self._scene_shift: Optional[torch.Tensor] = None

    # ------------------------------------------------------------------------------------------------ nn.Module

    def forward(self, particles_or_state, steps: int, controls=None, *, particles: Optional[Particles] = None,
                **options) -> State:
        """The final State after ``steps`` steps: ``sim(particles, T)`` is ``sim.rollout(particles, T).final``.

        particles_or_state: Particles (start from their initial state), or a State to continue from; then
            ``particles=`` gives the per-particle constants (mass, vol, E, nu, material).
        controls and ``options`` (start_step, checkpoint_every, keep, record_every, on_step) as in :meth:`rollout`;
        use :meth:`rollout` for the kept states and frames. Differentiable like a rollout.
        A list of Particles is a batch of independent scenes (mpmtorch.BatchedScenes): one final State per scene,
        ``controls`` then one control per scene (or None)."""
        if isinstance(particles_or_state, (list, tuple)):
            if particles is not None:
                raise TypeError("Simulator.forward: particles= is only for a start from a State")
            batch = self.__dict__.get("_batched")
            if batch is None:
                from .batched import BatchedScenes  # batched.py builds on this module

                batch = BatchedScenes(self)
                object.__setattr__(self, "_batched", batch)  # not a submodule: it holds this simulator
            return batch(particles_or_state, steps, controls, **options)
        if isinstance(particles_or_state, State):
            if particles is None:
                raise TypeError("Simulator.forward: starting from a State needs particles= (their per-particle "
                                "constants: mass, vol, E, nu, material)")
            return self.rollout(particles, steps, controls, state=particles_or_state, **options).final
        if not isinstance(particles_or_state, Particles):
            raise TypeError(f"Simulator.forward: the first argument must be mpmtorch Particles or a State, got "
                            f"{type(particles_or_state).__name__}")
        if particles is not None:
            raise TypeError("Simulator.forward: particles= is only for a start from a State")
        return self.rollout(particles_or_state, steps, controls, **options).final

    def get_extra_state(self) -> dict:
        """The scene constants, in plain numbers and strings (a state_dict stays loadable with weights_only=True)."""
        walls = (self.walls.left, self.walls.right, self.walls.bottom, self.walls.top, self.walls.back,
                 self.walls.front)
        return {"grid": {"res": list(self.grid.res), "dx": self.grid.dx, "origin": list(self.grid.origin)},
                "dt": self.dt, "gravity": list(self.gravity), "drag": self.drag,
                "walls": [[w.kind, int(w.band)] for w in walls], "order": self.order,
                "out_of_domain": self.out_of_domain, "mass_threshold": self.mass_threshold, "min_J": self.min_J}

    def set_extra_state(self, state: dict) -> None:
        try:
            g = state["grid"]
            grid = Grid(res=tuple(g["res"]), dx=g["dx"], origin=tuple(g["origin"]))
            walls = Walls(*(Wall(kind, band) for kind, band in state["walls"]))
            scene = {k: state[k] for k in ("dt", "gravity", "drag", "order", "out_of_domain", "mass_threshold",
                                           "min_J")}
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"Simulator.load_state_dict: the saved scene constants are not a Simulator's "
                             f"({exc})") from exc
        self._set_scene(grid=grid, walls=walls, **scene)

    # ------------------------------------------------------------------------------------------------ set-up

    def prepare(self, particles: Particles) -> Body:
        """Validate a particle set once and derive the per-particle constants of a rollout."""
        p = particles
        n = p.n
        D = self.grid.dim
        if p.x.dim() != 2 or p.x.shape[1] != D:
            raise ValueError(f"Simulator: particles.x must be [N, {D}] on this {D}D grid (res {self.grid.res}), got "
                             f"{list(p.x.shape)}")
        if p.x.dtype not in (torch.float32, torch.float64):
            raise TypeError(f"Simulator: particles.x must be float32 or float64, got {p.x.dtype}")
        for name in ("mass", "vol", "E", "nu"):
            t = getattr(p, name)
            if t.shape != (n,) or t.dtype != p.x.dtype or t.device != p.x.device:
                raise ValueError(f"Simulator: particles.{name} must be a [{n}] {p.x.dtype} tensor on {p.x.device}")
        if p.material.shape != (n,):
            raise ValueError(f"Simulator: particles.material must be [{n}]")
        mat = p.material.to(torch.int64)
        n_materials = len(self.materials)
        counts = [0] * n_materials
        threshold = self.mass_threshold
        if n:
            # Every check of the particle set in one host read: ids, nu, masses and volumes, the mean mass (the
            # default mass threshold) and the particle count of each material.
            # E = 0 is a stress-free body (free fall); a negative or non-finite E has no meaning.
            e_ok = torch.isfinite(p.E) & (p.E >= 0)
            per_material = (mat[:, None] == torch.arange(n_materials, device=mat.device)).sum(0)
            summary = torch.cat([torch.stack([mat.min(), mat.max()]).to(torch.float64),
                                 torch.stack([((p.nu > -1) & (p.nu < 0.5)).all(), (p.mass > 0).all(),
                                              (p.vol > 0).all(), e_ok.all()]).to(torch.float64),
                                 p.mass.detach().mean().to(torch.float64).reshape(1),
                                 per_material.to(torch.float64)]).tolist()
            mat_min, mat_max, nu_ok, mass_ok, vol_ok, E_ok, mean_mass = summary[:7]
            counts = [int(c) for c in summary[7:]]
            if mat_min < 0 or mat_max >= n_materials:
                raise ValueError(f"Simulator: particles.material holds ids outside [0, {n_materials}) — one "
                                 f"per entry of the materials list")
            if not nu_ok:
                raise ValueError("Simulator: Poisson ratio nu must lie in (-1, 0.5) for every particle")
            if not (mass_ok and vol_ok):
                raise ValueError("Simulator: particle masses and volumes must be positive")
            if not E_ok:
                i = int(torch.nonzero(~e_ok)[0])
                raise ValueError(f"Simulator: Young's modulus E must be finite and >= 0 (0: stress-free) for every "
                                 f"particle; particle {i} has E = {float(p.E[i]):.3g}")
            if threshold is None:
                threshold = default_mass_threshold(mean_mass, p.x.dtype)
        elif threshold is None:
            threshold = default_mass_threshold(0.0, p.x.dtype)
        mu, lam = lame_parameters(p.E, p.nu)
        kernel = torch.zeros(n, dtype=torch.int32, device=p.x.device)
        groups = []
        for k, m in enumerate(self.materials):
            if counts[k] == 0:
                continue
            if not _needs_group(m):
                # A compiled material with no hook needs no index list (no nonzero: its size is a host read).
                if m.kernel_id:
                    kernel = kernel.masked_fill(mat == k, m.kernel_id)
                continue
            idx = torch.nonzero(mat == k).flatten()
            groups.append((m, idx))
            if m.kernel_id is not None:
                kernel[idx] = m.kernel_id
        torch_groups = [(m, idx) for m, idx in groups if m.kernel_id is None]
        plastic_state = {}
        for m, _ in groups:
            for name in m.plastic_state:
                plastic_state.setdefault(name, m)
        mu_k, lam_k = _kernel_lame(mu, lam, torch_groups)
        body = Body(mass=p.mass.contiguous(), vol=p.vol.contiguous(), mu=mu_k.contiguous(), lam=lam_k.contiguous(),
                    kernel_material=kernel, torch_groups=torch_groups,
                    harden_groups=[g for g in groups if g[0].declares("harden")],
                    project_groups=[g for g in groups if g[0].declares("project")],
                    reset_groups=[g for g in groups if g[0].declares("reset")],
                    plastic_state=plastic_state, mass_threshold=float(threshold), mu_full=mu, lam_full=lam)
        return body

    def initial_state(self, particles: Particles) -> State:
        """The particles' initial state, with the plastic state of every material that particles use and that
        carries one (nothing extra for elastic scenes)."""
        s = particles.initial_state()
        plastic = {}
        for k, m in enumerate(self.materials):
            for name in m.plastic_state:
                if name not in plastic and bool((particles.material == k).any()):
                    plastic[name] = m.initial_plastic(name, particles.n, particles.dtype,
                                                      particles.x.device).contiguous()
        return State(s.x.contiguous(), s.v.contiguous(), s.C.contiguous(), s.F.contiguous(), plastic=plastic)

    def stable_dt(self, particles: Particles, state: Optional[State] = None, cfl: float = 0.5) -> float:
        """The CFL time step of these particles on this grid (see mpmtorch.cfl_dt)."""
        if particles.n == 0:
            raise ValueError("Simulator.stable_dt: the particle set is empty (N = 0); a time step needs at least one "
                             "particle's wave speed")
        rho = particles.mass / particles.vol
        return cfl_dt(particles.E.detach(), particles.nu.detach(), rho.detach(), self.grid.dx,
                      None if state is None else state.v, cfl)

    # ------------------------------------------------------------------------------------------------ one step

    def stress(self, F: torch.Tensor, plastic, body: Body) -> torch.Tensor:
        """Kirchhoff stress [N, D, D] of every particle. plastic: State.plastic (name -> [N]; a tensor means Jp)."""
        if isinstance(plastic, torch.Tensor):
            plastic = {"Jp": plastic}
        mu, lam = body.mu, body.lam
        for m, idx in body.harden_groups:
            if m.kernel_id is not None:  # torch-stress materials harden their own slice below
                mu_g, lam_g = m.harden(mu[idx], lam[idx], _group_plastic(plastic, m, idx))
                mu, lam = mu.index_copy(0, idx, mu_g), lam.index_copy(0, idx, lam_g)
        if self.backend == "compiled":
            tau = StressFunction.apply(F, mu, lam, body.kernel_material, ())
        else:
            tau = reference.kirchhoff_stress(F, mu, lam, body.kernel_material)
        for m, idx in body.torch_groups:
            mu_g, lam_g = body.mu_full[idx], body.lam_full[idx]
            if m.declares("harden"):
                mu_g, lam_g = m.harden(mu_g, lam_g, _group_plastic(plastic, m, idx))
            tau = tau.index_copy(0, idx, m.stress(F[idx], mu_g, lam_g))
        return tau

    def step(self, state: State, body: Body) -> State:
        """Advance one step: stress, fused substep, then the materials' projection and F reset hooks. Controls act
        on the state before it (see :meth:`rollout`). Where the stress runs inside the substep op, see
        :meth:`fuses_stress`."""
        F = state.F
        params = self._substep_params(body)
        if self.fuses_stress(body):
            x, v, C, F_new = substep_elastic_with(state.x, state.v, state.C, F, body.mu, body.lam,
                                                  body.kernel_material, body.mass, body.vol, params)
        else:
            tau = self.stress(F, state.plastic, body)
            x, v, C, F_new = substep_with(state.x, state.v, state.C, F, tau, body.mass, body.vol, params,
                                          backend=self.backend)
        plastic = state.plastic
        if body.project_groups:
            plastic = dict(plastic)
            for m, idx in body.project_groups:
                F_g, new = m.project(F_new[idx], _group_plastic(plastic, m, idx))
                F_new = F_new.index_copy(0, idx, F_g)
                for name, value in new.items():
                    plastic[name] = plastic[name].index_copy(0, idx, value)
        for m, idx in body.reset_groups:
            F_new = F_new.index_copy(0, idx, m.reset(F_new[idx]))
        return State(x, v, C, F_new, plastic=plastic)

    def _substep_params(self, body: Body) -> SubstepParams:
        params = body.substep_params
        if params is None:
            params = body.substep_params = SubstepParams.build(
                self.grid.origin, self.grid.dx, self.grid.res, self.order, self.dt, self.gravity, self.drag,
                body.mass_threshold, self._wall_kind, self._wall_band, self.out_of_domain == "clamp", self._tiles)
        return params

    def batches_steps(self, body: Body, state: State) -> bool:
        """Whether a rollout may run several steps as one op (``rollout_elastic``: one Python call and one autograd
        node for a stretch of steps instead of one per step), where nothing happens in Python between them: the step
        is the fused op alone (:meth:`fuses_stress`), with no plastic state, projection, F reset or per-step check
        (:meth:`check_flags` is None) and no torch.func transform or torch.compile tracing. The rollout then cuts
        stretches at control steps, kept and recorded steps and checkpoints, and runs step by step with ``on_step``.
        The same bits as step by step, except the gradients w.r.t. parameters every step reads (E, nu, masses) in a
        rollout of several stretches: autograd then adds each stretch's sum where it added each step's term, so they
        agree to rounding. It saves the per-step cost of the Python call, the dispatcher and autograd (20-30 us of
        forward and 45-65 us of forward+backward a step on the README's machine: Speed). :attr:`batch_steps` = False
        turns it off."""
        return (self.batch_steps and self.fuses_stress(body) and not state.plastic and not body.project_groups
                and not body.reset_groups and not self._check_names(body)
                and torch._C._functorch.maybe_current_level() is None and not torch.compiler.is_compiling())

    def _batched_steps(self, state: State, body: Body, controls, t0: int, t1: int) -> tuple[State, Body]:
        """Steps t0..t1-1 as one op; the controls act at t0 only (the caller cut the stretch at their steps)."""
        acted, acted_body = (state, body) if controls is None else controls.act(t0, state, body)
        try:
            x, v, C, F = rollout_elastic_with(acted.x, acted.v, acted.C, acted.F, acted_body.mu, acted_body.lam,
                                              acted_body.kernel_material, acted_body.mass, acted_body.vol,
                                              self._substep_params(acted_body), t1 - t0, typed_errors=False)
        except ValueError:
            # Step by step from the stretch's start (the same bits): raises the error of the step that fails, with
            # its step number and input state, as a rollout without stretches does.
            with torch.no_grad():
                s, b = state.detach(), body
                for t in range(t0, t1):
                    s, b = self._checked_step(s, b, controls, t)
            raise
        return State(x, v, C, F, plastic=acted.plastic), acted_body

    def fuses_stress(self, body: Body) -> bool:
        """Whether a step runs the stress inside the substep op (``substep_elastic``: one op and one autograd node
        per step, the stress recomputed in the backward instead of saved) rather than the stress op and then the
        substep op. It does where every particle's stress is a compiled material's and none hardens (the stress is
        a function of F, mu and lam alone): in 2D, in 3D without gradients, and in 3D with gradients where the fused
        backward decomposes F once (:func:`fused_3d_backward_decomposes_once`: CPU kernels with SIMD lanes). Elsewhere
        in 3D with gradients the two ops run: a fused backward one particle at a time evaluates the 3D closest
        rotation (a Jacobi SVD) twice per particle, where the two ops' backward reads the saved stress (36 more bytes
        per particle-step in float32). With the Jacobi SVD one particle at a time (~0.5 us) a 3,648-particle ball's
        forward+backward took 12.0-12.9 ms a step fused against 9.2-10.1 ms. With it in SIMD lanes and the rotation
        kept from the backward's stress pass for the VJP (session 14), the fused peer ball took 0.82-1.06x the two
        ops' time (README, Speed: "The 3D rotation kept for its VJP") and keeps no stress. Both give the same bits at
        the baseline kernel level; :attr:`fuse_stress` = False turns the fused op off everywhere."""
        return (self.fuse_stress and self.backend == "compiled" and not (body.torch_groups or body.harden_groups)
                and (self.grid.dim == 2 or not torch.is_grad_enabled()
                     or fused_3d_backward_decomposes_once(body.mass.device)))

    # ------------------------------------------------------------------------------------------------ rollouts

    def rollout(self, particles: Particles, steps: int, controls=None,
                state: Optional[State] = None, start_step: int = 0, checkpoint_every: int = 0,
                keep: Sequence[int] = (), record_every: int = 0,
                on_step: Optional[Callable[[int, State], None]] = None) -> Rollout:
        """Run ``steps`` steps from ``state`` (default: the particles' initial state) starting at ``start_step``.

        controls: a StepControl (e.g. mpmtorch.FControl, or mpmtorch.Controls holding several) or a list of them;
            each acts at the start of every step t (absolute step numbers) through act(t, state, body).
        checkpoint_every: 0 keeps every step's inputs for the backward; K > 0 recomputes segments of K steps.
        keep: absolute steps whose start-of-step state is returned in ``Rollout.states`` (with autograd history).
        record_every: store detached positions every that many steps (and the last) in ``Rollout.frames``.
        Raises NonFiniteError / OutOfDomainError (SimulationError) naming the step; ``err.last_good_state`` is the
        detached state at the start of the failing step.
        """
        if steps < 0:
            raise ValueError(f"Simulator.rollout: steps must be >= 0, got {steps}")
        if particles.n == 0:
            raise ValueError("Simulator.rollout: the particle set is empty (N = 0); a rollout needs at least one "
                             "particle")
        controls = _as_step_control(controls)
        body = self.prepare(particles)
        if state is None:
            state = self.initial_state(particles)
        if state.n != particles.n:
            raise ValueError(f"Simulator.rollout: state has {state.n} particles but particles has {particles.n}")
        missing = [name for name in body.plastic_state if name not in state.plastic]
        if missing:
            raise ValueError(f"Simulator.rollout: the state lacks the plastic state {missing} that material "
                             f"{type(body.plastic_state[missing[0]]).__name__} carries; start from "
                             f"sim.initial_state(particles)")
        if self.dt_policy == "error" or (self.dt_policy == "warn" and not self._dt_reported):
            limit = self.stable_dt(particles, state, cfl=CFL_LIMIT)
            if self.dt > limit:
                self._dt_reported = True
            check_dt(self.dt, limit, self.dt_policy)
        keep = set(int(k) for k in keep)
        # Steps where something happens between steps in Python cut the stretches that run as one op.
        stretches = on_step is None and not (checkpoint_every and torch.is_grad_enabled()) and \
            self.batches_steps(body, state)
        cuts = _control_steps(controls) if stretches else None
        if cuts is not None:
            cuts = sorted(set(cuts) | keep)
        out = Rollout(final=state)
        checks = None if self.check_every == 1 else _PendingChecks(self.check_every, start_step, state, body)
        t, end = start_step, start_step + steps
        if record_every:
            out.frames.append(state.x.detach().clone())
            out.frame_steps.append(t)
        while t < end:
            seg_end = min(end, t + checkpoint_every) if checkpoint_every and torch.is_grad_enabled() else t + 1
            if t in keep:
                out.states[t] = state
            # Keep segments from crossing kept steps so their states exist.
            for k in sorted(keep):
                if t < k < seg_end:
                    seg_end = k
            if cuts is not None:
                seg_end = _stretch_end(t, end, cuts, record_every)
            try:
                if cuts is not None and seg_end - t > 1:
                    state, body = self._batched_steps(state, body, controls, t, seg_end)
                elif seg_end - t > 1:
                    state, body = self._checkpointed_segment(state, body, controls, t, seg_end, checks)
                else:
                    state, body = self._checked_step(state, body, controls, t, checks)
            except SimulationError as exc:
                # A step that fails on a state an unread check would have refused: the earlier error is the one.
                if checks is not None and checks.window[0] < exc.step:
                    self._replay(checks, controls, exc.step + 1)
                raise
            if checks is not None and checks.due(seg_end):
                self._read_checks(checks, controls, seg_end)
                checks.restart(seg_end, state, body)
            if on_step is not None or record_every:
                for s in range(t + 1, seg_end + 1):
                    if record_every and (s % record_every == 0 or s == end):
                        out.frames.append(state.x.detach().clone())
                        out.frame_steps.append(s)
                if on_step is not None:
                    on_step(seg_end, state)
            t = seg_end
        if checks is not None:
            checks.open = False
            if checks.window[0] < end:
                self._read_checks(checks, controls, end)
        if end in keep:
            out.states[end] = state
        out.final = state
        return out

    def _checked_step(self, state: State, body: Body, controls, t: int,
                      checks: Optional["_PendingChecks"] = None) -> tuple[State, Body]:
        acted, body = (state, body) if controls is None else controls.act(t, state, body)
        try:
            new = self.step(acted, body)
        except SimulationError:
            raise
        except OutOfGridError as exc:
            raise OutOfDomainError(f"step {t}: {exc}", t, exc.argument, state.detach()) from exc
        except (NonFiniteInputError, NonFiniteOutputError) as exc:
            # Outputs are named as the op names them (v_new, C_new, F_new); the quantity is the state's field.
            quantity = exc.argument.removesuffix("_new")
            raise NonFiniteError(f"step {t}: {exc}", t, quantity, state.detach()) from exc
        except OpError as exc:  # an undefined stress (neo-Hookean at J <= 0) or an invalid material id
            raise SimulationError(f"step {t}: {exc}", t, exc.argument, state.detach()) from exc
        flags = self.check_flags(new, body)
        if flags is not None:
            if checks is None:
                if bool(flags.any()):  # the one host read of a step's checks
                    self._raise_check(new, body, t, state)
            else:
                checks.add(flags)
        return new, body

    # ------------------------------------------------------------------------------------------------ checks

    def _check_names(self, body: Body) -> tuple[str, ...]:
        names = ()
        if self.check_finite and (self.backend == "reference" or body.torch_side):
            # The compiled substep checks its own outputs; what runs after it in torch (torch stress, plastic
            # projection, the fluid's F reset) and the reference path are checked here. v first: x' = x + dt v'.
            names = ("v", "C", "F", "x")
        if self.out_of_domain == "error":
            names += ("inside",)
        if self.min_J > 0:
            names += ("J",)
        return names

    def check_flags(self, state: State, body: Body) -> Optional[torch.Tensor]:
        """The checks this simulator makes after a step, as a [k] bool tensor (True: that check failed), without
        reading it on the host; None where none applies. In order: non-finite v, C, F, x (where torch work follows
        the kernels or backend='reference', with check_finite), a particle outside the grid (out_of_domain='error'),
        |det F| < min_J (min_J > 0). For a loop of one's own (e.g. a compiled step): read it when one wishes."""
        names = self._check_names(body)
        if not names:
            return None
        bad = []
        for name in names:
            if name == "inside":
                x = state.x.detach()
                lo, hi = self._domain(x)
                bad.append(~((x >= lo) & (x < hi)).all())
            elif name == "J":
                bad.append((_det(state.F.detach()).abs() < self.min_J).any())
            else:
                bad.append(~torch.isfinite(getattr(state, name).detach()).all())
        return torch.stack(bad)

    def _raise_check(self, new: State, body: Body, t: int, state: State) -> None:
        """Raise the error of the first failed check of step t (``new`` its output, ``state`` its input)."""
        for name in self._check_names(body):
            if name == "inside":
                # Checked after every step, so the error names the step that moved a particle out and
                # last_good_state is that step's (inside) input.
                self._check_inside(new, t, state)
            elif name == "J":
                J = _det(new.F.detach())
                crushed = J.abs() < self.min_J
                if bool(crushed.any()):
                    p = int(torch.nonzero(crushed)[0])
                    raise NonFiniteError(f"step {t}: particle {p} was crushed to J = det F = {float(J[p]):.3g} "
                                         f"(|J| < min_J = {self.min_J}); fixed-corotated has finite energy at J = 0 "
                                         f"and does not push back, so such a body stays collapsed. Use smaller "
                                         f"controls, a smaller dt, or neo-Hookean", t, "F", state.detach())
            elif not bool(torch.isfinite(getattr(new, name)).all()):
                raise NonFiniteError(f"step {t}: non-finite {name} after the step; lower dt or check the "
                                     f"stress / controls", t, name, state.detach())

    def _read_checks(self, checks: "_PendingChecks", controls, t: int) -> None:
        """Read the checks pending since the window's start (one host read); if one failed, replay the window step
        by step (no autograd) so the error names the step and carries its input state, as with check_every=1."""
        if checks.flags is not None and bool(checks.flags):
            self._replay(checks, controls, t)
            t0, state, _ = checks.window
            raise SimulationError(f"steps {t0}..{t - 1}: a check failed (check_every={checks.every}) but not when "
                                  f"the steps were replayed (CUDA float atomics are not bit-reproducible); rerun "
                                  f"with check_every=1", t0, "x", state.detach())

    def _replay(self, checks: "_PendingChecks", controls, t: int) -> None:
        """Run the steps from the window's start to t with every check read after its step (no autograd): raises
        the error check_every=1 raises, if it recurs."""
        t0, state, body = checks.window
        with torch.no_grad():
            s, b = state.detach(), body
            for u in range(t0, t):
                s, b = self._checked_step(s, b, controls, u)

    def _checkpointed_segment(self, state: State, body: Body, controls, t0: int, t1: int,
                              checks: Optional[_PendingChecks] = None) -> tuple[State, Body]:
        names = list(state.plastic)

        def run(x, v, C, F, *plastic):
            s, b = State(x, v, C, F, plastic=dict(zip(names, plastic))), body
            for t in range(t0, t1):
                s, b = self._checked_step(s, b, controls, t, checks)
            return (s.x, s.v, s.C, s.F) + tuple(s.plastic[k] for k in names), b

        tensors = (state.x, state.v, state.C, state.F) + tuple(state.plastic[k] for k in names)
        # A new name for the body out: ``run`` recomputes from the body in (the closure over ``body``).
        outs, body_out = checkpoint(run, *tensors, use_reentrant=False)
        return State(*outs[:4], plastic=dict(zip(names, outs[4:]))), body_out

    def _domain(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(lo [D], hi [D]) in x's dtype and device: a particle is inside iff lo <= x < hi on every axis. With tiled
        scenes, [N, D]: each particle's own scene's box, so a particle that leaves its tile is outside."""
        key = (x.dtype, x.device)
        if key not in self._domain_cache:
            lo_m, hi_m = margins(self.order)
            res = (self.grid.res[0] // self._tiles, *self.grid.res[1:])
            lo = torch.tensor([o + lo_m * self.grid.dx for o in self.grid.origin], dtype=x.dtype, device=x.device)
            hi = torch.tensor([o + (r - hi_m) * self.grid.dx for o, r in zip(self.grid.origin, res)],
                              dtype=x.dtype, device=x.device)
            self._domain_cache[key] = (lo, hi)
        lo, hi = self._domain_cache[key]
        if self._tiles > 1:
            shift = self._scene_shift.to(x.dtype)
            return lo + shift, hi + shift
        return lo, hi

    def _check_inside(self, state: State, step: int, last_good: State) -> None:
        x = state.x.detach()
        lo, hi = self._domain(x)
        bad = ~((x >= lo) & (x < hi)).all(dim=1)
        if bool(bad.any()):
            p = int(torch.nonzero(bad)[0])
            where = "the grid" if self._tiles == 1 else "its scene's grid (tile)"
            raise OutOfDomainError(f"step {step}: {self.describe_particle(p)} left {where} in this step, to x = "
                                   f"{tuple(x[p].tolist())} (out_of_domain='error')", step, "x", last_good.detach())

    def describe_particle(self, p: int) -> str:
        """How errors name particle p ("particle p"; BatchedScenes' tiled simulator names the scene too)."""
        return f"particle {p}"


class _PendingChecks:
    """A rollout's check flags not yet read on the host (check_every != 1), and the window they cover: the step,
    state and body where it starts (a replay needs them)."""

    def __init__(self, every: int, t0: int, state: State, body: Body):
        self.every = every
        self.flags: Optional[torch.Tensor] = None  # 0-d bool: some check failed in the window
        self.window = (t0, state, body)
        self.open = True  # closed at the end of the rollout: a checkpoint's recompute in the backward adds nothing

    def add(self, flags: torch.Tensor) -> None:
        if not self.open:
            return
        bad = flags.any()
        self.flags = bad if self.flags is None else self.flags | bad

    def due(self, t: int) -> bool:
        return self.every > 0 and t - self.window[0] >= self.every

    def restart(self, t: int, state: State, body: Body) -> None:
        self.flags, self.window = None, (t, state, body)
