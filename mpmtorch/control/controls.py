"""Deformation-gradient controls applied at chosen steps (the report's spacetime control).

Modes, per particle p at control step t (applied to F at the start of step t, before its stress is computed):
  add       F <- F + U        (the authors' code; U = 0 is a no-op)
  multiply  F <- U F          (U = I is a no-op)
  set       F <- U            (the report's Fig. 2)
"""

from __future__ import annotations

from typing import Iterable, Mapping, Optional

import torch

CONTROL_MODES = ("add", "multiply", "set")


def apply_control(F: torch.Tensor, U: torch.Tensor, mode: str) -> torch.Tensor:
    """Apply one control U [N, 2, 2] to F [N, 2, 2] (differentiable in both)."""
    if mode == "add":
        return F + U
    if mode == "multiply":
        return U @ F
    if mode == "set":
        return U.expand_as(F) if U.shape != F.shape else U
    raise ValueError(f"apply_control: mode must be one of {CONTROL_MODES}, got {mode!r}")


def neutral_control(n: int, mode: str, dtype=torch.float64, device=None, F: Optional[torch.Tensor] = None):
    """The control that leaves F unchanged: 0 for add, I for multiply, F itself (or I) for set."""
    if mode == "add":
        return torch.zeros(n, 2, 2, dtype=dtype, device=device)
    if mode == "multiply":
        return torch.eye(2, dtype=dtype, device=device).expand(n, 2, 2).clone()
    if mode == "set":
        return F.detach().clone() if F is not None else torch.eye(2, dtype=dtype, device=device).expand(n, 2, 2).clone()
    raise ValueError(f"neutral_control: mode must be one of {CONTROL_MODES}, got {mode!r}")


class ControlSchedule:
    """Controls keyed by the step at which they act: ``{step: U [N, 2, 2]}`` in one mode."""

    def __init__(self, controls: Mapping[int, torch.Tensor], mode: str = "add"):
        if mode not in CONTROL_MODES:
            raise ValueError(f"ControlSchedule: mode must be one of {CONTROL_MODES}, got {mode!r}")
        self.mode = mode
        self.controls = dict(controls)
        for step, U in self.controls.items():
            if int(step) < 0:
                raise ValueError(f"ControlSchedule: control steps must be >= 0, got {step}")
            if not isinstance(U, torch.Tensor) or U.dim() != 3 or tuple(U.shape[1:]) != (2, 2):
                raise ValueError(f"ControlSchedule: control at step {step} must be a [N, 2, 2] tensor")

    @staticmethod
    def every(stride: int, steps: int, n: int, mode: str = "add", dtype=torch.float64, device=None,
              requires_grad: bool = True) -> "ControlSchedule":
        """Neutral controls at steps 0, stride, 2 stride, ... < steps (the report's reduced control timesteps)."""
        if stride < 1:
            raise ValueError(f"ControlSchedule.every: stride must be >= 1, got {stride}")
        ctrl = {}
        for t in range(0, steps, stride):
            U = neutral_control(n, mode, dtype, device)
            ctrl[t] = U.requires_grad_(requires_grad)
        return ControlSchedule(ctrl, mode)

    @property
    def steps(self) -> list[int]:
        return sorted(self.controls)

    def get(self, step: int) -> Optional[torch.Tensor]:
        return self.controls.get(step)

    def parameters(self) -> Iterable[torch.Tensor]:
        return [self.controls[t] for t in self.steps]

    def __len__(self) -> int:
        return len(self.controls)
