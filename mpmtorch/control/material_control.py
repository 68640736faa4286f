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

from .body_control import BodyControl
from .controls import _same


class MaterialControl(BodyControl):
    """Per-particle E and nu controls ``{step: s [N, 2]}`` about base values E0 [N] (Pa) and nu0 [N]."""

    kind = "material"
    base_words = {"E0": "values E0", "nu0": "values nu0"}

    def __init__(self, E0: torch.Tensor, nu0: torch.Tensor, controls: Mapping[int, torch.Tensor],
                 nu_range: Sequence[float] = (-0.95, 0.495), max_log_ratio: Optional[float] = None,
                 name: str = "material", step_scale: float = 1.0):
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
        self.nu_range, self.max_log_ratio = (lo, hi), max_log_ratio
        q = ((nu0.detach() - lo) / (hi - lo))
        self._z0 = torch.log(q) - torch.log1p(-q)  # [N] logit: the neutral point of the nu parameter
        super().__init__(E0.shape[0], (2,), controls, name, step_scale)

    @classmethod
    def every(cls, stride: int, steps: int, E0: torch.Tensor, nu0: torch.Tensor, requires_grad: bool = True,
              **kwargs) -> "MaterialControl":
        """Neutral controls at steps 0, stride, 2 stride, ... < steps; E0, nu0 [N] (e.g. particles.E, particles.nu)."""
        times = cls.neutral_steps("MaterialControl", stride, steps)
        ctrl = {t: E0.new_zeros(E0.shape[0], 2).requires_grad_(requires_grad) for t in times}
        return cls(E0, nu0, ctrl, **kwargs)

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

    def body_at(self, step: int, body):
        E, nu = self.values(step)
        return body.with_elasticity(E, nu, {self._key: step})

    def _bases(self) -> dict:
        return {"E0": self.E0, "nu0": self.nu0}

    def _settings(self) -> dict:
        return {"nu_range": list(self.nu_range), "max_log_ratio": self.max_log_ratio}

    @classmethod
    def concatenate(cls, controls: Sequence["MaterialControl"], sizes: Sequence[int]) -> "MaterialControl":
        """One material control over several scenes' concatenated particles (mpmtorch.BatchedScenes): the same
        steps and parametrization in each; E0, nu0 and every step's s stacked in scene order (the map from s to
        E, nu is per particle, so each scene gets what its own control gives)."""
        what = "MaterialControl.concatenate"
        _same(what, "control steps", [c.steps for c in controls])
        _same(what, "nu_range", [c.nu_range for c in controls])
        _same(what, "max_log_ratio", [c.max_log_ratio for c in controls])
        _same(what, "step_scale", [c.step_scale for c in controls])
        for b, (c, n) in enumerate(zip(controls, sizes)):
            if c.E0.shape[0] != n:
                raise ValueError(f"{what}: scene {b}'s control is about {c.E0.shape[0]} particles, the scene has {n}")
        return cls(torch.cat([c.E0 for c in controls]), torch.cat([c.nu0 for c in controls]),
                   {t: torch.cat([c.controls[t] for c in controls]) for t in controls[0].steps},
                   nu_range=controls[0].nu_range, max_log_ratio=controls[0].max_log_ratio, name=controls[0].name,
                   step_scale=controls[0].step_scale)

    @classmethod
    def from_state_dict(cls, sd: Mapping) -> "MaterialControl":
        return cls(sd["E0"], sd["nu0"], {int(k): s for k, s in sd["controls"].items()},
                   nu_range=tuple(sd["nu_range"]), max_log_ratio=sd.get("max_log_ratio"),
                   name=sd.get("name", "material"), step_scale=float(sd.get("step_scale", 1.0)))
