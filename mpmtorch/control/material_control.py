"""Material-parameter controls: per-particle Young's modulus E and Poisson ratio nu at chosen control steps.

A second control kind, written only against the :class:`mpmtorch.control.Control` protocol (the solvers,
checkpoints and run directories need nothing else). The parameters at control step t_k are s_k [N, 2]; from step t_k
until the next control step the stress uses (before the first control step, the particles' own E, nu hold)

    E  = E0 exp(b tanh(s[:, 0] / b))      (b = max_log_ratio; without it E = E0 exp(s[:, 0]): positive, unbounded)
    nu = lo + (hi - lo) sigmoid(z0 + s[:, 1]),   z0 = logit((nu0 - lo) / (hi - lo)),   (lo, hi) = nu_range

so E stays positive and nu stays inside (lo, hi) within (-1, 0.5) whatever the optimizer does. s = 0 is neutral: E0
exactly, nu0 to round-off. A larger E raises the wave speed: keep dt below ``Simulator.stable_dt`` of the largest E
(or bound it with ``max_log_ratio``).
"""

from __future__ import annotations

from typing import Mapping, Optional, Sequence

import torch

from .controls import Control, _copy_values, _same, latest_step


class MaterialControl(Control):
    """Per-particle E and nu controls ``{step: s [N, 2]}`` about base values E0 [N] (Pa) and nu0 [N]."""

    kind = "material"

    def __init__(self, E0: torch.Tensor, nu0: torch.Tensor, controls: Mapping[int, torch.Tensor],
                 nu_range: Sequence[float] = (-0.95, 0.495), max_log_ratio: Optional[float] = None,
                 name: str = "material"):
        lo, hi = (float(v) for v in nu_range)
        if not (-1.0 < lo < hi < 0.5):
            raise ValueError(f"MaterialControl: nu_range must satisfy -1 < lo < hi < 0.5, got {tuple(nu_range)}")
        if max_log_ratio is not None and not max_log_ratio > 0:
            raise ValueError(f"MaterialControl: max_log_ratio must be > 0, got {max_log_ratio}")
        if E0.dim() != 1 or nu0.shape != E0.shape:
            raise ValueError(f"MaterialControl: E0 and nu0 must be [N] tensors, got {list(E0.shape)} and "
                             f"{list(nu0.shape)}")
        if not bool((E0 > 0).all()):
            raise ValueError("MaterialControl: E0 must be positive")
        if not bool(((nu0 > lo) & (nu0 < hi)).all()):
            raise ValueError(f"MaterialControl: every nu0 must lie inside nu_range ({lo}, {hi})")
        self.E0, self.nu0 = E0, nu0
        self.nu_range, self.max_log_ratio, self._name = (lo, hi), max_log_ratio, str(name)
        q = ((nu0.detach() - lo) / (hi - lo))
        self._z0 = torch.log(q) - torch.log1p(-q)  # [N] logit: the neutral point of the nu parameter
        self.controls = {int(k): s for k, s in controls.items()}
        for step, s in self.controls.items():
            if step < 0:
                raise ValueError(f"MaterialControl: control steps must be >= 0, got {step}")
            if not isinstance(s, torch.Tensor) or tuple(s.shape) != (E0.shape[0], 2):
                raise ValueError(f"MaterialControl: the control at step {step} must be a [{E0.shape[0]}, 2] tensor")
        self._steps = sorted(self.controls)
        self._key = ("material", id(self))

    @classmethod
    def every(cls, stride: int, steps: int, E0: torch.Tensor, nu0: torch.Tensor, requires_grad: bool = True,
              **kwargs) -> "MaterialControl":
        """Neutral controls at steps 0, stride, 2 stride, ... < steps; E0, nu0 [N] (e.g. particles.E, particles.nu)."""
        if stride < 1:
            raise ValueError(f"MaterialControl.every: stride must be >= 1, got {stride}")
        ctrl = {t: E0.new_zeros(E0.shape[0], 2).requires_grad_(requires_grad) for t in range(0, steps, stride)}
        return cls(E0, nu0, ctrl, **kwargs)

    @property
    def name(self) -> str:
        return self._name

    @property
    def steps(self) -> list[int]:
        return list(self._steps)

    def parameters_at(self, step: int) -> list[torch.Tensor]:
        s = self.controls.get(step)
        return [] if s is None else [s]

    def values(self, step: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(E [N], nu [N]) set by the control at control step ``step``."""
        s = self.controls[step]
        log_ratio = s[:, 0]
        if self.max_log_ratio is not None:
            b = self.max_log_ratio
            log_ratio = b * torch.tanh(log_ratio / b)
        lo, hi = self.nu_range
        E = self.E0 * torch.exp(log_ratio)
        nu = lo + (hi - lo) * torch.sigmoid(self._z0.to(s.dtype) + s[:, 1])
        return E, nu

    def act(self, step: int, state, body):
        # The values of the latest control step hold until the next one; a body records which it carries, so a
        # rollout that starts between control steps (Algorithm 1 from a cached state) gets them at its first step.
        k = latest_step(self._steps, step)
        if k is None or body.applied.get(self._key) == k:
            return state, body
        E, nu = self.values(k)
        return state, body.with_elasticity(E, nu, {self._key: k})

    def neutral(self, step: int) -> list[torch.Tensor]:
        s = self.controls[step]
        return [torch.zeros_like(s)]

    def state_dict(self) -> dict:
        return {"kind": self.kind, "name": self._name, "nu_range": list(self.nu_range),
                "max_log_ratio": self.max_log_ratio, "E0": self.E0.detach().cpu(), "nu0": self.nu0.detach().cpu(),
                "controls": {int(k): s.detach().cpu() for k, s in self.controls.items()}}

    def load_state_dict(self, sd: Mapping) -> None:
        what = "MaterialControl.load_state_dict"
        if sd.get("kind") != self.kind:
            raise ValueError(f"{what}: a {sd.get('kind')!r} control cannot load into a material control")
        for key, mine in (("E0", self.E0), ("nu0", self.nu0)):
            saved = sd.get(key)
            if not isinstance(saved, torch.Tensor) or saved.shape != mine.shape or not torch.equal(
                    saved.to(mine.dtype), mine.detach().cpu()):
                raise ValueError(f"{what}: the saved control is about other base values {key}; it belongs to "
                                 f"another scene")
        if list(sd.get("nu_range", self.nu_range)) != list(self.nu_range) or \
                sd.get("max_log_ratio") != self.max_log_ratio:
            raise ValueError(f"{what}: saved parametrization (nu_range {sd.get('nu_range')}, max_log_ratio "
                             f"{sd.get('max_log_ratio')}) differs from this control's")
        _copy_values(what, self.controls, sd["controls"])

    @classmethod
    def concatenate(cls, controls: Sequence["MaterialControl"], sizes: Sequence[int]) -> "MaterialControl":
        """One material control over several scenes' concatenated particles (mpmtorch.BatchedScenes): the same
        steps and parametrization in each; E0, nu0 and every step's s stacked in scene order (the map from s to
        E, nu is per particle, so each scene gets what its own control gives)."""
        what = "MaterialControl.concatenate"
        _same(what, "control steps", [c.steps for c in controls])
        _same(what, "nu_range", [c.nu_range for c in controls])
        _same(what, "max_log_ratio", [c.max_log_ratio for c in controls])
        for b, (c, n) in enumerate(zip(controls, sizes)):
            if c.E0.shape[0] != n:
                raise ValueError(f"{what}: scene {b}'s control is about {c.E0.shape[0]} particles, the scene has {n}")
        return cls(torch.cat([c.E0 for c in controls]), torch.cat([c.nu0 for c in controls]),
                   {t: torch.cat([c.controls[t] for c in controls]) for t in controls[0].steps},
                   nu_range=controls[0].nu_range, max_log_ratio=controls[0].max_log_ratio, name=controls[0].name)

    @classmethod
    def from_state_dict(cls, sd: Mapping) -> "MaterialControl":
        return cls(sd["E0"], sd["nu0"], {int(k): s for k, s in sd["controls"].items()},
                   nu_range=tuple(sd["nu_range"]), max_log_ratio=sd.get("max_log_ratio"),
                   name=sd.get("name", "material"))

    def describe(self) -> str:
        return self._name
