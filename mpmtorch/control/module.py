"""A control's tensors as a torch module: ``ControlModule(control)`` (or ``control.as_module()``).

Learnable tensors (leaves that require grad: the values a solver optimizes) become ``nn.Parameter``s and the others
(base values such as a material control's E0, nu0, a non-learnable control) buffers, registered under their
attribute names (a dict of per-step tensors as ``<attr>_<step>``, e.g. ``controls_10``; a :class:`Controls`
collection as one submodule per control name). The control is re-pointed at the registered tensors, so
``.parameters()`` feeds an optimizer, ``.to(device, dtype)``, ``state_dict()`` / ``load_state_dict()`` and
``copy.deepcopy`` do what a torch user expects, and the module acts as the control itself (``controls=module`` in
a rollout; ``act``, ``steps``, ``parameters_at`` and ``neutral`` are the control's).

The control protocol's own ``state_dict()`` (kind, mode, steps: what checkpoints and run directories store) is
unchanged and still reached as ``module.control.state_dict()``. Wrap a control before building an optimizer over
it: the parameters are new tensor objects sharing the control's storage, and only they follow ``.to()``.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from .controls import Control, Controls

__all__ = ["ControlModule"]


class ControlModule(nn.Module):
    """The tensors of ``control`` (any kind that keeps its tensors as attributes or {step: tensor} dicts) as the
    parameters and buffers of a module that acts as that control."""

    def __init__(self, control: Control):
        super().__init__()
        if isinstance(control, ControlModule):
            control = control.control
        if not callable(getattr(control, "act", None)) or not callable(getattr(control, "parameters_at", None)):
            raise TypeError(f"ControlModule: {type(control).__name__} does not implement the Control protocol")
        object.__setattr__(self, "control", control)  # a plain attribute: the control is not itself a module
        self._slots: list[tuple[str, str, Any]] = []  # (registered name, attribute, step or None)
        if isinstance(control, Controls):
            self.items = nn.ModuleDict({c.name: ControlModule(c) for c in control.items})
            control.items = [m.control for m in self.items.values()]
            return
        for attr, value in list(vars(control).items()):
            if isinstance(value, torch.Tensor):
                self._adopt(attr.lstrip("_"), attr, None, value)
            elif isinstance(value, dict) and value and all(isinstance(t, torch.Tensor) for t in value.values()):
                for key, t in value.items():
                    self._adopt(f"{attr.lstrip('_')}_{key}", attr, key, t)
        self._point_control()

    def _adopt(self, name: str, attr: str, key, t: torch.Tensor) -> None:
        if t.is_leaf and t.requires_grad:
            self.register_parameter(name, t if isinstance(t, nn.Parameter) else nn.Parameter(t))
        else:
            self.register_buffer(name, t.detach())
        self._slots.append((name, attr, key))

    def _point_control(self) -> None:
        """Point the control's attributes at the registered tensors (after registration and after ``_apply``,
        which replaces buffers by converted copies)."""
        for name, attr, key in self._slots:
            t = self._parameters[name] if name in self._parameters else self._buffers[name]
            if key is None:
                setattr(self.control, attr, t)
            else:
                getattr(self.control, attr)[key] = t

    def _apply(self, fn, *args, **kwargs):
        out = super()._apply(fn, *args, **kwargs)
        self._point_control()
        return out

    # -------------------------------------------------------------------------------- the control protocol

    @property
    def steps(self) -> list[int]:
        return self.control.steps

    @property
    def name(self) -> str:
        return self.control.name

    def parameters_at(self, step: int) -> list[torch.Tensor]:
        return self.control.parameters_at(step)

    def act(self, step: int, state, body):
        return self.control.act(step, state, body)

    def neutral(self, step: int) -> list[torch.Tensor]:
        return self.control.neutral(step)

    def forward(self, step: int, state, body):
        """``module(step, state, body)`` is ``act``: a control is a function of the step's state."""
        return self.control.act(step, state, body)
