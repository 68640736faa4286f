"""What the per-particle body-constant controls (material parameters, mass) share.

A :class:`BodyControl` owns one tensor s_k [N, ...] per control step t_k. The values it sets (a kind's
:meth:`BodyControl.body_at`) hold from t_k until the next control step; before the first one the body's own constants
hold. s = 0 is neutral in every kind. A body records which control step's values it carries (``Body.applied``), so a
rollout that starts between control steps (Algorithm 1 from a cached state) gets them at its first step and a step
that changes nothing costs nothing.

A kind defines ``kind``, ``body_at(step, body)`` (the body with the values of control step ``step``),
``_bases()`` (its base tensors by state_dict key: the scene it belongs to), ``_settings()`` (the parametrization's
settings by state_dict key) and ``from_state_dict``; the constructor checks, step lists, state_dict round trip and
the load-time checks are here.
"""

from __future__ import annotations

import math
from typing import Mapping

import torch

from .controls import Control, _copy_values, latest_step


class BodyControl(Control):
    """Per-particle controls ``{step: s [N, *tail]}`` of a body's constants (subclass it; see the module)."""

    kind = ""
    # How the load-time error names each base tensor (by state_dict key).
    base_words: dict = {}

    def __init__(self, n: int, tail: tuple, controls: Mapping[int, torch.Tensor], name: str,
                 step_scale: float = 1.0):
        what = type(self).__name__
        if not (isinstance(step_scale, (int, float)) and math.isfinite(step_scale) and step_scale > 0):
            raise ValueError(f"{what}: step_scale must be a finite number > 0 (1: the same normalized step as F), "
                             f"got {step_scale!r}")
        self._name, self.step_scale = str(name), float(step_scale)
        self.controls = {int(k): s for k, s in controls.items()}
        shape = (int(n), *tail)
        for step, s in self.controls.items():
            if step < 0:
                raise ValueError(f"{what}: control steps must be >= 0, got {step}")
            if not isinstance(s, torch.Tensor) or tuple(s.shape) != shape:
                got = list(s.shape) if isinstance(s, torch.Tensor) else type(s).__name__
                raise ValueError(f"{what}: the control at step {step} must be a {list(shape)} tensor, got {got}")
        if not self.controls:
            raise ValueError(f"{what}: needs at least one control step")
        self._steps = sorted(self.controls)
        self._key = (self.kind, id(self))

    @staticmethod
    def neutral_steps(what: str, stride: int, steps: int, hold_once: bool = False) -> list[int]:
        """Control steps 0, stride, 2 stride, ... < steps; with ``hold_once``, stride 0 means one control at step 0
        held for the whole horizon."""
        if stride < (0 if hold_once else 1):
            raise ValueError(f"{what}.every: stride must be >= {0 if hold_once else 1}, got {stride}")
        return list(range(0, steps, stride)) if stride else [0]

    @property
    def name(self) -> str:
        return self._name

    @property
    def steps(self) -> list[int]:
        return list(self._steps)

    def parameters_at(self, step: int) -> list[torch.Tensor]:
        s = self.controls.get(step)
        return [] if s is None else [s]

    def body_at(self, step: int, body):
        """The body carrying the values of control step ``step``, marked with ``{self._key: step}``."""
        raise NotImplementedError

    def act(self, step: int, state, body):
        k = latest_step(self._steps, step)
        if k is None or body.applied.get(self._key) == k:
            return state, body
        return state, self.body_at(k, body)

    def neutral(self, step: int) -> list[torch.Tensor]:
        return [torch.zeros_like(self.controls[step])]

    def _bases(self) -> dict:
        raise NotImplementedError

    def _settings(self) -> dict:
        raise NotImplementedError

    def state_dict(self) -> dict:
        return {"kind": self.kind, "name": self._name, "step_scale": self.step_scale, **self._settings(),
                **{k: v.detach().cpu() for k, v in self._bases().items()},
                "controls": {int(k): s.detach().cpu() for k, s in self.controls.items()}}

    def load_state_dict(self, sd: Mapping) -> None:
        what = f"{type(self).__name__}.load_state_dict"
        if sd.get("kind") != self.kind:
            raise ValueError(f"{what}: a {sd.get('kind')!r} control cannot load into a {self.kind} control")
        for key, mine in self._bases().items():
            saved = sd.get(key)
            if not isinstance(saved, torch.Tensor) or saved.shape != mine.shape or not torch.equal(
                    saved.to(mine.dtype), mine.detach().cpu()):
                raise ValueError(f"{what}: the saved control is about other base {self.base_words.get(key, key)}; "
                                 f"it belongs to another scene")
        mine = self._settings()
        saved = {k: sd.get(k, v) for k, v in mine.items()}
        if any((list(saved[k]) if isinstance(v, (list, tuple)) else saved[k]) != v for k, v in mine.items()):
            shown = ", ".join(f"{k} {saved[k]}" for k in mine)
            raise ValueError(f"{what}: saved parametrization ({shown}) differs from this control's")
        _copy_values(what, self.controls, sd["controls"])

    def describe(self) -> str:
        return self._name
