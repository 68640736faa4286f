"""Controls: what a spacetime control problem optimizes, and how it acts on a simulation at its steps.

One protocol, :class:`Control`, for every kind. A control owns tensors to optimize at each of its control steps and
acts at the start of a step on the state and the body's per-particle constants (the physics layer's
``StepControl``: ``act(step, state, body) -> (state, body)``). Solvers, checkpoints and the app only use the
protocol, so a new kind (material parameters, mass, colour, ...) is one subclass in one file.

:class:`FControl` -- deformation-gradient controls, per particle p at control step t (applied to F at the start of
step t, before its stress is computed):
  add       F <- F + U        (the authors' code; U = 0 is a no-op)
  multiply  F <- U F          (U = I is a no-op)
  set       F <- U            (the report's Fig. 2)
``ControlSchedule`` is its former name.

:class:`Controls` -- several controls used together (e.g. an F control and a material control); itself a Control.
"""

from __future__ import annotations

import bisect
from typing import Iterable, Mapping, Optional, Sequence

import torch

CONTROL_MODES = ("add", "multiply", "set")


def apply_control(F: torch.Tensor, U: torch.Tensor, mode: str) -> torch.Tensor:
    """Apply one control U [N, D, D] to F [N, D, D], D = 2 or 3 (differentiable in both)."""
    if mode == "add":
        return F + U
    if mode == "multiply":
        return U @ F
    if mode == "set":
        return U.expand_as(F) if U.shape != F.shape else U
    raise ValueError(f"apply_control: mode must be one of {CONTROL_MODES}, got {mode!r}")


def neutral_control(n: int, mode: str, dtype=torch.float64, device=None, F: Optional[torch.Tensor] = None,
                    dim: int = 2):
    """The control [n, dim, dim] that leaves F unchanged: 0 for add, I for multiply, F itself (or I) for set."""
    D = int(dim)
    if mode == "add":
        return torch.zeros(n, D, D, dtype=dtype, device=device)
    if mode == "multiply":
        return torch.eye(D, dtype=dtype, device=device).expand(n, D, D).clone()
    if mode == "set":
        return F.detach().clone() if F is not None else torch.eye(D, dtype=dtype, device=device).expand(n, D, D).clone()
    raise ValueError(f"neutral_control: mode must be one of {CONTROL_MODES}, got {mode!r}")


class Control:
    """The control protocol (subclass it; a subclass registers itself under its ``kind``).

    Attributes / methods a kind defines:
      kind                      class attribute: the name its state_dict carries ('F', 'material', ...)
      name                      the key of this control in a :class:`Controls` collection (default: kind)
      steps                     sorted control steps it acts on
      parameters_at(step)       the tensors to optimize at that step ([] where it does not act)
      act(step, state, body)    -> (state, body): act at the start of ``step`` (a no-op elsewhere)
      neutral(step)             the values of parameters_at(step) that make act a no-op
      state_dict()              plain tensors / numbers / strings only (loadable with weights_only=True), with
                                'kind'; ``from_state_dict(sd)`` (classmethod) rebuilds the control from it
      load_state_dict(sd)       copy the values of a state_dict into this control's tensors in place (the same
                                steps and shapes, else ValueError)
      concatenate(cs, sizes)    classmethod (optional): one control over the concatenated particles of several
                                scenes (sizes: their particle counts) that acts on each scene as its own control
                                would; how mpmtorch.BatchedScenes takes one control per scene
      step_scale                how far one normalized Algorithm 1 step moves this kind's parameters, relative to
                                F's (see :meth:`step_groups_at`); 1 unless a kind or instance says otherwise
    """

    kind: str = ""
    kinds: dict = {}
    # Algorithm 1 normalizes each control's gradient on its own (``Algorithm1(normalize_per_kind=True)``): a step of
    # length a moves every kind's parameters by a * step_scale in that kind's own parametrization (the Frobenius norm
    # over all particles), whatever the scale of its raw gradient. Every built-in parametrization is dimensionless and
    # of order 1 per particle at the neutral point (F - I, log E / E0, logit nu, log m / m0), so 1 is each one's
    # natural scale: about a / sqrt(N) per particle in every kind.
    step_scale: float = 1.0

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if cls.kind:
            Control.kinds[cls.kind] = cls

    @property
    def name(self) -> str:
        return self.kind

    @property
    def steps(self) -> list[int]:
        raise NotImplementedError

    def parameters_at(self, step: int) -> list[torch.Tensor]:
        raise NotImplementedError

    def parameters(self) -> list[torch.Tensor]:
        """Every tensor to optimize, in step order."""
        return [p for t in self.steps for p in self.parameters_at(t)]

    def step_groups_at(self, step: int) -> list[tuple[str, float, list[torch.Tensor]]]:
        """The tensors of ``parameters_at(step)`` in groups a solver normalizes on their own: [(name, step_scale,
        tensors)], one group per control (empty where it does not act). Their concatenation is parameters_at(step)."""
        ps = self.parameters_at(step)
        return [(self.name, float(self.step_scale), ps)] if ps else []

    def act(self, step: int, state, body):
        raise NotImplementedError

    def neutral(self, step: int) -> list[torch.Tensor]:
        raise NotImplementedError

    def state_dict(self) -> dict:
        raise NotImplementedError

    def load_state_dict(self, sd: Mapping) -> None:
        raise NotImplementedError

    @classmethod
    def from_state_dict(cls, sd: Mapping) -> "Control":
        """Rebuild a control of any registered kind from its state_dict."""
        kind = sd.get("kind") if isinstance(sd, Mapping) else None
        if cls is Control:
            if kind not in Control.kinds:
                raise ValueError(f"Control.from_state_dict: unknown control kind {kind!r} (known: "
                                 f"{sorted(Control.kinds)}); import the module that defines it first")
            return Control.kinds[kind].from_state_dict(sd)
        raise NotImplementedError

    def describe(self) -> str:
        """A short label for logs and metrics."""
        return self.name

    def as_module(self):
        """This control's tensors as the parameters (learnable ones) and buffers of a torch module that acts as
        this control (mpmtorch.control.module.ControlModule): ``.parameters()``, ``.to()``, ``state_dict()``."""
        from .module import ControlModule

        return ControlModule(self)

    def __len__(self) -> int:
        return len(self.steps)


def _copy_values(what: str, targets: Mapping[int, torch.Tensor], values: Mapping) -> None:
    """Copy ``values`` {step: tensor} into ``targets`` {step: tensor} in place, checking steps and shapes."""
    values = {int(k): v for k, v in values.items()}
    if set(values) != set(targets):
        raise ValueError(f"{what}: the saved control steps {sorted(values)} differ from this problem's "
                         f"{sorted(targets)}")
    for k, v in values.items():
        if not isinstance(v, torch.Tensor) or v.shape != targets[k].shape:
            shape = list(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
            raise ValueError(f"{what}: the saved control at step {k} has shape {shape}, this problem's has "
                             f"{list(targets[k].shape)}")
    with torch.no_grad():
        for k, v in values.items():
            targets[k].copy_(v)


class FControl(Control):
    """Deformation-gradient controls keyed by the step at which they act: ``{step: U [N, D, D]}`` in one mode,
    D = 2 or 3 (the same at every step)."""

    kind = "F"

    def __init__(self, controls: Mapping[int, torch.Tensor], mode: str = "add", name: str = "F"):
        if mode not in CONTROL_MODES:
            raise ValueError(f"ControlSchedule: mode must be one of {CONTROL_MODES}, got {mode!r}")
        self.mode, self._name = mode, str(name)
        self.controls = {int(k): U for k, U in controls.items()}
        for step, U in self.controls.items():
            if int(step) < 0:
                raise ValueError(f"ControlSchedule: control steps must be >= 0, got {step}")
            if not isinstance(U, torch.Tensor) or U.dim() != 3 or tuple(U.shape[1:]) not in ((2, 2), (3, 3)):
                got = list(U.shape) if isinstance(U, torch.Tensor) else type(U).__name__
                raise ValueError(f"ControlSchedule: control at step {step} must be a [N, 2, 2] (2D) or [N, 3, 3] "
                                 f"(3D) tensor, got {got}")
        dims = {U.shape[1] for U in self.controls.values()}
        if len(dims) > 1:
            raise ValueError(f"ControlSchedule: controls mix dimensions {sorted(dims)}; use one D at every step")

    @classmethod
    def every(cls, stride: int, steps: int, n: int, mode: str = "add", dtype=torch.float64, device=None,
              requires_grad: bool = True, dim: int = 2) -> "FControl":
        """Neutral controls at steps 0, stride, 2 stride, ... < steps (the report's reduced control timesteps)."""
        if stride < 1:
            raise ValueError(f"ControlSchedule.every: stride must be >= 1, got {stride}")
        ctrl = {}
        for t in range(0, steps, stride):
            U = neutral_control(n, mode, dtype, device, dim=dim)
            ctrl[t] = U.requires_grad_(requires_grad)
        return cls(ctrl, mode)

    @property
    def name(self) -> str:
        return self._name

    @property
    def steps(self) -> list[int]:
        return sorted(self.controls)

    def get(self, step: int) -> Optional[torch.Tensor]:
        return self.controls.get(step)

    def parameters_at(self, step: int) -> list[torch.Tensor]:
        U = self.controls.get(step)
        return [] if U is None else [U]

    def act(self, step: int, state, body):
        U = self.controls.get(step)
        if U is None:
            return state, body
        D = state.F.shape[1]
        if U.dim() != 3 or tuple(U.shape[1:]) != (D, D):
            raise ValueError(f"ControlSchedule: control at step {step} must be a [N, {D}, {D}] tensor on this {D}D "
                             f"simulation, got {list(U.shape)}")
        return state.replace(F=apply_control(state.F, U, self.mode).contiguous()), body

    def neutral(self, step: int) -> list[torch.Tensor]:
        U = self.controls[step]
        return [neutral_control(U.shape[0], self.mode, U.dtype, U.device, dim=U.shape[1])]

    def state_dict(self) -> dict:
        return {"kind": self.kind, "name": self._name, "mode": self.mode,
                "controls": {int(k): U.detach().cpu() for k, U in self.controls.items()}}

    def load_state_dict(self, sd: Mapping) -> None:
        if sd.get("kind", self.kind) != self.kind:
            raise ValueError(f"FControl.load_state_dict: a {sd.get('kind')!r} control cannot load into an F control")
        if sd.get("mode", self.mode) != self.mode:
            raise ValueError(f"FControl.load_state_dict: saved mode {sd.get('mode')!r}, this control's is "
                             f"{self.mode!r}")
        _copy_values("FControl.load_state_dict", self.controls, sd["controls"])

    @classmethod
    def concatenate(cls, controls: Sequence["FControl"], sizes: Sequence[int]) -> "FControl":
        """One F control over the concatenated particles of several scenes (mpmtorch.BatchedScenes): the same mode
        and control steps in each; U at step t is the scenes' U_t stacked in scene order, so gradients reach each
        scene's own tensors. A [1, D, D] U (broadcast over a scene) is expanded to its scene's size."""
        _same("FControl.concatenate", "mode", [c.mode for c in controls])
        _same("FControl.concatenate", "control steps", [c.steps for c in controls])
        merged = {}
        for t in controls[0].steps:
            parts = []
            for b, (c, n) in enumerate(zip(controls, sizes)):
                U = c.controls[t]
                if U.shape[0] != n:
                    if U.shape[0] != 1:
                        raise ValueError(f"FControl.concatenate: scene {b}'s control at step {t} has {U.shape[0]} "
                                         f"rows for {n} particles (give [N, D, D] or [1, D, D])")
                    U = U.expand(n, *U.shape[1:])
                parts.append(U)
            merged[t] = torch.cat(parts)
        return cls(merged, controls[0].mode, name=controls[0].name)

    @classmethod
    def from_state_dict(cls, sd: Mapping) -> "FControl":
        return cls({int(k): U for k, U in sd["controls"].items()}, sd.get("mode", "add"), sd.get("name", "F"))

    def describe(self) -> str:
        return self.mode


ControlSchedule = FControl


class Controls(Control):
    """Several controls used together, acting in their order at every step; itself a Control (a StepControl for
    the simulator). Names (``control.name``) must be distinct: they key the state_dict."""

    kind = "controls"

    def __init__(self, controls: Sequence[Control] = ()):
        self.items = list(controls)
        for c in self.items:
            if not callable(getattr(c, "act", None)) or not callable(getattr(c, "parameters_at", None)):
                raise TypeError(f"Controls: {type(c).__name__} does not implement the Control protocol")
        names = [c.name for c in self.items]
        if len(set(names)) != len(names):
            raise ValueError(f"Controls: control names must be distinct, got {names}")
        self._steps = sorted({t for c in self.items for t in c.steps})

    @staticmethod
    def of(controls) -> "Controls":
        """``controls`` as a Controls: a Controls as is, one control or a list of them wrapped."""
        if isinstance(controls, Controls):
            return controls
        if controls is None:
            return Controls([])
        if isinstance(controls, (list, tuple)):
            return Controls(controls)
        return Controls([controls])

    @property
    def name(self) -> str:
        return "+".join(c.name for c in self.items)

    @property
    def steps(self) -> list[int]:
        return list(self._steps)

    def __iter__(self):
        return iter(self.items)

    def __getitem__(self, name: str) -> Control:
        for c in self.items:
            if c.name == name:
                return c
        raise KeyError(f"Controls: no control named {name!r} (have {[c.name for c in self.items]})")

    def parameters_at(self, step: int) -> list[torch.Tensor]:
        return [p for c in self.items for p in c.parameters_at(step)]

    def parameters(self) -> list[torch.Tensor]:
        return [p for t in self._steps for p in self.parameters_at(t)]

    def step_groups_at(self, step: int) -> list[tuple[str, float, list[torch.Tensor]]]:
        """One group per control that acts at ``step`` (a duck-typed control without step_groups_at is one group
        of scale 1)."""
        groups = []
        for c in self.items:
            own = getattr(c, "step_groups_at", None)
            if callable(own):
                groups += own(step)
            else:
                ps = c.parameters_at(step)
                if ps:
                    groups.append((c.name, 1.0, ps))
        return groups

    def act(self, step: int, state, body):
        for c in self.items:
            state, body = c.act(step, state, body)
        return state, body

    def neutral(self, step: int) -> list[torch.Tensor]:
        return [v for c in self.items if step in c.steps for v in c.neutral(step)]

    def state_dict(self) -> dict:
        return {"kind": self.kind, "controls": {c.name: c.state_dict() for c in self.items}}

    def load_state_dict(self, sd: Mapping) -> None:
        if sd.get("kind") != self.kind:
            if len(self.items) != 1:
                raise ValueError(f"Controls.load_state_dict: a single {sd.get('kind')!r} control's state cannot "
                                 f"load into {len(self.items)} controls")
            self.items[0].load_state_dict(sd)
            return
        saved = sd["controls"]
        if set(saved) != {c.name for c in self.items}:
            raise ValueError(f"Controls.load_state_dict: saved controls {sorted(saved)}, this problem has "
                             f"{sorted(c.name for c in self.items)}")
        for c in self.items:
            c.load_state_dict(saved[c.name])

    @classmethod
    def concatenate(cls, controls: Sequence["Controls"], sizes: Sequence[int]) -> "Controls":
        """Several scenes' collections (the same names, kinds and order in each) as one: each named control
        concatenated by its kind."""
        _same("Controls.concatenate", "control names", [[c.name for c in cs.items] for cs in controls])
        merged = []
        for k, first in enumerate(controls[0].items):
            kind = type(first)
            parts = [cs.items[k] for cs in controls]
            if any(type(c) is not kind for c in parts):
                raise TypeError(f"Controls.concatenate: control {first.name!r} is of different kinds across scenes")
            if not hasattr(kind, "concatenate"):
                raise TypeError(f"Controls.concatenate: {kind.__name__} has no concatenate(controls, sizes)")
            merged.append(kind.concatenate(parts, sizes))
        return cls(merged)

    @classmethod
    def from_state_dict(cls, sd: Mapping) -> "Controls":
        if sd.get("kind") != cls.kind:
            return Controls([Control.from_state_dict(sd)])
        return Controls([Control.from_state_dict(v) for v in sd["controls"].values()])

    def describe(self) -> str:
        return ", ".join(c.describe() for c in self.items)


def _same(what: str, name: str, values: Sequence) -> None:
    """Scenes' controls concatenate only where they agree on ``name``: the first disagreement, named."""
    for b, v in enumerate(values):
        if v != values[0]:
            raise ValueError(f"{what}: scene {b}'s {name} {v!r} differ from scene 0's {values[0]!r}; controls of a "
                             f"batch concatenate only where every scene's agree")


def latest_step(steps: Sequence[int], step: int) -> Optional[int]:
    """The last of the sorted ``steps`` that is <= ``step``, or None (controls that hold from their step on)."""
    i = bisect.bisect_right(steps, step)
    return steps[i - 1] if i else None


def _all_tensors(obj) -> Iterable[torch.Tensor]:
    if isinstance(obj, torch.Tensor):
        yield obj
    elif isinstance(obj, Mapping):
        for v in obj.values():
            yield from _all_tensors(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from _all_tensors(v)
