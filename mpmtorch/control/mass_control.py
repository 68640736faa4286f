"""Mass controls: per-particle masses at chosen control steps (report §6.6).

A control kind written only against the :class:`mpmtorch.control.Control` protocol. The parameters at control step
t_k are s_k [N]; from step t_k until the next control step the particles weigh (before the first control step, their
own masses m0 hold)

    r = b tanh(s / b)          (b = max_log_ratio; without it r = s)
    m = m0 exp(r)              (conserve=False: positive whatever the optimizer does)
    m = M m0 exp(r) / sum_q m0_q exp(r_q),   M = sum m0        (conserve=True: a softmax, the total mass is kept)

s = 0 is neutral (m0 exactly). The masses act through ``Body.with_mass``: inertia and gravity change, the stress
(per unit volume) does not. A loss that reads the particles' masses must read the controlled ones: pass
:meth:`MassControl.final_mass` (a callable) as the loss's ``mass``; the app does. With the total not conserved, or a
target whose masses are weights, compare mass distributions (``losses.DensityLoss``).
"""

from __future__ import annotations

from typing import Mapping, Optional, Sequence

import torch

from .body_control import BodyControl
from .controls import _same


class MassControl(BodyControl):
    """Per-particle mass controls ``{step: s [N]}`` about base masses m0 [N]."""

    kind = "mass"
    base_words = {"mass0": "masses"}

    def __init__(self, mass0: torch.Tensor, controls: Mapping[int, torch.Tensor], conserve: bool = True,
                 max_log_ratio: Optional[float] = None, name: str = "mass", step_scale: float = 1.0,
                 segments: Optional[Sequence[int]] = None):
        if not isinstance(mass0, torch.Tensor) or mass0.dim() != 1:
            raise ValueError("MassControl: mass0 must be an [N] tensor")
        if not bool(torch.isfinite(mass0).all()) or not bool((mass0 > 0).all()):
            raise ValueError("MassControl: mass0 must be positive and finite (a particle cannot weigh <= 0)")
        if max_log_ratio is not None and not max_log_ratio > 0:
            raise ValueError(f"MassControl: max_log_ratio must be > 0, got {max_log_ratio}")
        self.mass0, self.conserve, self.max_log_ratio = mass0, bool(conserve), max_log_ratio
        super().__init__(mass0.shape[0], (), controls, name, step_scale)
        # segments: the particle counts of scenes concatenated by :meth:`concatenate`; conserve keeps each scene's
        # total (a softmax per segment). None: one scene. A concatenated control lives for one batched rollout, so
        # state_dict does not carry segments (checkpoints store each scene's own control).
        self.segments = None if segments is None else [int(n) for n in segments]
        if self.segments is not None and sum(self.segments) != mass0.shape[0]:
            raise ValueError(f"MassControl: segments {self.segments} must add up to the {mass0.shape[0]} particles")

    @classmethod
    def every(cls, stride: int, steps: int, mass0: torch.Tensor, requires_grad: bool = True,
              **kwargs) -> "MassControl":
        """Neutral controls at steps 0, stride, 2 stride, ... < steps; ``stride=0``: one control at step 0, held for
        the whole horizon (a body whose mass is redistributed once)."""
        times = cls.neutral_steps("MassControl", stride, steps, hold_once=True)
        ctrl = {t: mass0.new_zeros(mass0.shape[0]).requires_grad_(requires_grad) for t in times}
        return cls(mass0, ctrl, **kwargs)

    def values(self, step: int) -> torch.Tensor:
        """Masses [N] set by the control at control step ``step``."""
        r = self.controls[step]
        if self.max_log_ratio is not None:
            b = self.max_log_ratio
            r = b * torch.tanh(r / b)
        m0 = self.mass0.to(r.dtype)
        if self.conserve:
            # A softmax of log m0 + r, scaled to the base total (shifted by its max: no overflow for large r).
            z = torch.log(m0) + r
            if self.segments is not None:
                return torch.cat([m.sum() * torch.softmax(zs, 0)
                                  for m, zs in zip(m0.split(self.segments), z.split(self.segments))])
            return m0.sum() * torch.softmax(z, 0)
        return m0 * torch.exp(r)

    def final_mass(self) -> torch.Tensor:
        """The masses [N] the particles carry at the end of the horizon (the last control step's): what a loss on
        the final state weighs them by."""
        return self.values(self._steps[-1])

    def body_at(self, step: int, body):
        return body.with_mass(self.values(step), {self._key: step})

    def _bases(self) -> dict:
        return {"mass0": self.mass0}

    def _settings(self) -> dict:
        return {"conserve": self.conserve, "max_log_ratio": self.max_log_ratio}

    @classmethod
    def concatenate(cls, controls: Sequence["MassControl"], sizes: Sequence[int]) -> "MassControl":
        """One mass control over several scenes' concatenated particles (mpmtorch.BatchedScenes): the same steps
        and parametrization in each; with ``conserve`` each scene keeps its own total (segments)."""
        what = "MassControl.concatenate"
        _same(what, "control steps", [c.steps for c in controls])
        _same(what, "conserve", [c.conserve for c in controls])
        _same(what, "max_log_ratio", [c.max_log_ratio for c in controls])
        _same(what, "step_scale", [c.step_scale for c in controls])
        segments = []
        for b, (c, n) in enumerate(zip(controls, sizes)):
            if c.mass0.shape[0] != n:
                raise ValueError(f"{what}: scene {b}'s control is about {c.mass0.shape[0]} particles, the scene has "
                                 f"{n}")
            segments += c.segments if c.segments is not None else [n]
        return cls(torch.cat([c.mass0 for c in controls]),
                   {t: torch.cat([c.controls[t] for c in controls]) for t in controls[0].steps},
                   conserve=controls[0].conserve, max_log_ratio=controls[0].max_log_ratio, name=controls[0].name,
                   step_scale=controls[0].step_scale, segments=segments)

    @classmethod
    def from_state_dict(cls, sd: Mapping) -> "MassControl":
        return cls(sd["mass0"], {int(k): s for k, s in sd["controls"].items()}, conserve=bool(sd["conserve"]),
                   max_log_ratio=sd.get("max_log_ratio"), name=sd.get("name", "mass"),
                   step_scale=float(sd.get("step_scale", 1.0)))
