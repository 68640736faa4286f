"""Particle sets and the per-step particle state.

``Particles`` is what a user builds a body from: positions and the per-particle constants (mass, volume, material
index and Young's modulus / Poisson ratio), plus optional initial velocity, F and C. ``State`` is what a substep
advances: x, v, C, F and, only where a used material declares one, its named plastic state (snow: the plastic volume
ratio Jp).

Shapes: N particles, D = 2. x, v [N, D] (world units, units/s); C, F [N, D, D]; mass [N]; vol [N] (area);
material [N] int64 index into the scene's material list; E [N] Young's modulus (Pa); nu [N] Poisson ratio;
color [N, 3] optional RGB in [0, 1] (paint the particles carry, report §6.5: None costs nothing; the simulator
never reads it, losses and renderings do).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Mapping, Optional

import torch


class State:
    """The particle state one substep advances: x, v, C, F and the named plastic state of the materials that carry
    one (``plastic``: name -> [N] tensor over all particles; empty unless a used material declares state, e.g.
    snow's ``Jp``). ``State(x, v, C, F, Jp)`` and ``state.Jp`` stay the short form for snow's plastic ratio."""

    __slots__ = ("x", "v", "C", "F", "plastic")

    def __init__(self, x: torch.Tensor, v: torch.Tensor, C: torch.Tensor, F: torch.Tensor,
                 Jp: Optional[torch.Tensor] = None, plastic: Optional[Mapping[str, torch.Tensor]] = None):
        self.x = x  # [N, D]
        self.v = v  # [N, D]
        self.C = C  # [N, D, D]
        self.F = F  # [N, D, D]
        self.plastic = dict(plastic) if plastic else {}  # name -> [N]
        if Jp is not None:
            self.plastic["Jp"] = Jp

    @property
    def Jp(self) -> Optional[torch.Tensor]:
        """[N] plastic volume ratio (snow); None unless a material carries it."""
        return self.plastic.get("Jp")

    @Jp.setter
    def Jp(self, value: Optional[torch.Tensor]) -> None:
        if value is None:
            self.plastic.pop("Jp", None)
        else:
            self.plastic["Jp"] = value

    @property
    def n(self) -> int:
        return self.x.shape[0]

    def tensors(self) -> dict[str, torch.Tensor]:
        return {"x": self.x, "v": self.v, "C": self.C, "F": self.F, **self.plastic}

    def replace(self, **changes) -> "State":
        """A copy with some of x, v, C, F or plastic replaced (tensors are shared, not copied)."""
        kw = {"x": self.x, "v": self.v, "C": self.C, "F": self.F, "plastic": self.plastic}
        kw.update(changes)
        return State(**kw)

    def _map(self, fn) -> "State":
        return State(fn(self.x), fn(self.v), fn(self.C), fn(self.F),
                     plastic={k: fn(t) for k, t in self.plastic.items()})

    def detach(self) -> "State":
        return self._map(lambda t: t.detach())

    def clone(self) -> "State":
        return self._map(lambda t: t.clone())

    def to(self, *args, **kwargs) -> "State":
        """Every tensor moved / cast as ``Tensor.to(*args, **kwargs)`` (e.g. ``state.to("cuda")``,
        ``state.to(torch.float64)``); differentiable."""
        return self._map(lambda t: t.to(*args, **kwargs))

    def __repr__(self) -> str:
        names = ", ".join(f"{k}={list(t.shape)}" for k, t in self.tensors().items())
        return f"State({names})"


@dataclass
class Particles:
    """A set of particles: initial positions and per-particle constants."""

    x: torch.Tensor  # [N, D]
    mass: torch.Tensor  # [N]
    vol: torch.Tensor  # [N]
    E: torch.Tensor  # [N] Young's modulus (Pa)
    nu: torch.Tensor  # [N] Poisson ratio, in (-1, 0.5)
    material: torch.Tensor  # [N] int64 index into the scene's materials
    v: Optional[torch.Tensor] = None  # [N, D], zero if None
    F: Optional[torch.Tensor] = None  # [N, D, D], identity if None
    C: Optional[torch.Tensor] = None  # [N, D, D], zero if None
    color: Optional[torch.Tensor] = None  # [N, 3] RGB in [0, 1]; None: no colour

    def __post_init__(self):
        c = self.color
        if c is not None and (not isinstance(c, torch.Tensor) or c.dim() != 2 or c.shape[1] != 3
                              or c.shape[0] != self.x.shape[0]):
            raise ValueError(f"Particles: color must be an [N, 3] tensor with N = {self.x.shape[0]}, got "
                             f"{list(c.shape) if isinstance(c, torch.Tensor) else type(c).__name__}")
        if c is not None and c.numel() and not bool(((c >= 0) & (c <= 1)).all()):
            raise ValueError("Particles: color must lie in [0, 1] (RGB)")

    @property
    def n(self) -> int:
        return self.x.shape[0]

    @property
    def dtype(self) -> torch.dtype:
        return self.x.dtype

    @staticmethod
    def uniform(x: torch.Tensor, density: float, vol_per_particle: float, E: float, nu: float,
                material: int = 0) -> "Particles":
        """Particles of one material with equal volumes ``vol_per_particle`` and mass density ``density``."""
        n = x.shape[0]
        full = lambda value: torch.full((n,), float(value), dtype=x.dtype, device=x.device)  # noqa: E731
        return Particles(x=x, mass=full(density * vol_per_particle), vol=full(vol_per_particle), E=full(E),
                         nu=full(nu), material=torch.full((n,), int(material), dtype=torch.int64, device=x.device))

    def initial_state(self, plastic: bool = False) -> State:
        """x, v, C, F as given (defaults: zero v and C, identity F); ``plastic=True`` adds Jp = 1 (snow)."""
        n, D = self.x.shape
        eye = torch.eye(D, dtype=self.dtype, device=self.x.device)
        return State(
            x=self.x,
            v=self.v if self.v is not None else torch.zeros_like(self.x),
            C=self.C if self.C is not None else self.x.new_zeros(n, D, D),
            F=self.F if self.F is not None else eye.expand(n, D, D).clone(),
            Jp=self.x.new_ones(n) if plastic else None,
        )

    def to(self, device=None, dtype: Optional[torch.dtype] = None) -> "Particles":
        """These particles on ``device`` with floating-point fields in ``dtype`` (integer fields, e.g. material,
        keep theirs); ``p.to(torch.float64)`` and ``p.to("cuda")`` work as for a tensor. Differentiable: gradients
        reach the original tensors."""
        if isinstance(device, torch.dtype):
            device, dtype = None, device

        def move(t):
            if not isinstance(t, torch.Tensor):
                return t
            return t.to(device=device, dtype=dtype if t.is_floating_point() else None)

        return replace(self, **{f.name: move(getattr(self, f.name)) for f in fields(self)})

    def cat(self, other: "Particles") -> "Particles":
        """Concatenate two particle sets (several bodies or materials in one scene)."""
        def join(a, b, default):
            if a is None and b is None:
                return None
            a = default(self) if a is None else a
            b = default(other) if b is None else b
            return torch.cat([a, b])

        D = self.x.shape[1]
        return Particles(
            x=torch.cat([self.x, other.x]), mass=torch.cat([self.mass, other.mass]),
            vol=torch.cat([self.vol, other.vol]), E=torch.cat([self.E, other.E]), nu=torch.cat([self.nu, other.nu]),
            material=torch.cat([self.material, other.material]),
            v=join(self.v, other.v, lambda p: torch.zeros_like(p.x)),
            F=join(self.F, other.F, lambda p: torch.eye(D, dtype=p.dtype, device=p.x.device).expand(p.n, D, D).clone()),
            C=join(self.C, other.C, lambda p: p.x.new_zeros(p.n, D, D)),
            color=join(self.color, other.color, lambda p: p.x.new_ones(p.n, 3)),  # uncoloured particles: white
        )

    def with_state(self, state: State) -> "Particles":
        """These particles with positions, velocities, F and C taken from ``state`` (e.g. to extend an animation)."""
        return replace(self, x=state.x, v=state.v, F=state.F, C=state.C)
