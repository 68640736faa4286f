"""Typed errors of the ops: what a kernel's status (kind, argument, index) becomes in Python.

A compiled kernel never reports failure as text: it returns a status, the C++ glue raises it as a ValueError (so a
direct ``torch.ops.mpmtorch.*`` call fails loudly too) and keeps it for ``torch.ops.mpmtorch.last_status()``; the
ops layer turns that status into one of the exceptions below, built from the fields. The reference twins raise the
same exceptions directly. Callers (the simulator) branch on the exception type and read ``op``, ``argument`` and
``index``; nothing parses a message.

The numbering of kinds and arguments is the C++ contract of csrc/op_status.h.
"""

from __future__ import annotations

from typing import Optional

import torch

__all__ = [
    "OpError",
    "OutOfGridError",
    "NonFiniteInputError",
    "NonFiniteOutputError",
    "UndefinedStressError",
    "InvalidMaterialError",
    "STATUS_KINDS",
    "STATUS_ARGUMENTS",
    "from_status",
    "last_status",
]

# StatusKind and StatusArg of csrc/op_status.h, by number.
STATUS_KINDS = {0: "ok", 1: "out_of_grid", 2: "non_finite_input", 3: "non_finite_output", 4: "undefined_stress",
                5: "invalid_material"}
STATUS_ARGUMENTS = {0: None, 1: "x", 2: "F", 3: "material", 4: "v_new", 5: "C_new", 6: "F_new"}


class OpError(ValueError):
    """An op refused its input or produced an unusable output.

    Fields: ``op`` (e.g. ``"mpmtorch.substep"``), ``argument`` (the input or output named, e.g. ``"x"``,
    ``"v_new"``), ``index`` (the first failing particle), ``kind`` (one of STATUS_KINDS' names)."""

    kind = "op_error"

    def __init__(self, op: str, argument: Optional[str], index: int, detail: str = ""):
        self.op = op
        self.argument = argument
        self.index = int(index)
        super().__init__(self.describe(detail))

    def describe(self, detail: str) -> str:  # pragma: no cover - overridden
        return f"{self.op}: {self.argument} at index {self.index} {detail}"


class OutOfGridError(OpError):
    """A particle's B-spline stencil leaves the grid (its position is finite)."""

    kind = "out_of_grid"

    def describe(self, detail: str) -> str:
        return (f"{self.op}: particle {self.index} at {self.argument} = {detail} has a B-spline stencil outside the "
                f"grid; move it inside, enlarge the grid, or let the simulator clamp (out_of_domain='clamp')")


class NonFiniteInputError(OpError):
    """A particle input holds NaN or inf."""

    kind = "non_finite_input"

    def describe(self, detail: str) -> str:
        return (f"{self.op}: particle {self.index} has a non-finite position {self.argument} = {detail}; the state "
                f"diverged earlier (check dt against mpmtorch.cfl_dt) or the input holds NaN/inf")


class NonFiniteOutputError(OpError):
    """The op produced NaN or inf in output ``argument`` at particle ``index``."""

    kind = "non_finite_output"

    def describe(self, detail: str) -> str:
        return (f"{self.op}: the step produced a non-finite {self.argument} at particle {self.index}. Usual causes: "
                f"dt above the stable limit (see mpmtorch.cfl_dt), a non-finite stress or control, or an exploding "
                f"material parameter")


class UndefinedStressError(OpError):
    """The material's stress is undefined for this particle's F (neo-Hookean with J = det F <= 0)."""

    kind = "undefined_stress"

    def describe(self, detail: str) -> str:
        return (f"{self.op}: neo-Hookean stress is undefined for J = det F <= 0, and particle {self.index} has "
                f"J = {detail}. Use fixed_corotated (which handles inversion), a smaller dt, or smaller controls")


class InvalidMaterialError(OpError):
    """A particle's material id is not a built-in material."""

    kind = "invalid_material"

    def describe(self, detail: str) -> str:
        return (f"{self.op}: particle {self.index} has material id {detail}; valid ids are 0 (fixed_corotated), "
                f"1 (neo_hookean), 2 (fluid)")


_BY_KIND = {cls.kind: cls for cls in (OutOfGridError, NonFiniteInputError, NonFiniteOutputError,
                                      UndefinedStressError, InvalidMaterialError)}


def _detail(kind: str, tensor: Optional[torch.Tensor], index: int) -> str:
    """The failing entry, for the message (error path only)."""
    if tensor is None or not 0 <= index < tensor.shape[0]:
        return "?"
    row = tensor[index].detach()
    if kind == "undefined_stress":
        return f"{float(torch.linalg.det(row.double())):.6g}"
    if row.dim() == 0:
        return str(row.item())
    return str(tuple(float(c) for c in row.reshape(-1).tolist()))


def from_status(op: str, kind: str, argument: Optional[str], index: int,
                tensor: Optional[torch.Tensor] = None) -> OpError:
    """The typed exception of a status; ``tensor`` is the input the status names (for the message)."""
    return _BY_KIND[kind](op, argument, index, _detail(kind, tensor, index))


def last_status() -> tuple[str, Optional[str], int]:
    """(kind, argument, index) of the last failed compiled op call on this thread."""
    kind, argument, index = torch.ops.mpmtorch.last_status()
    return STATUS_KINDS[kind], STATUS_ARGUMENTS[argument], index


def raise_typed(op: str, exc: ValueError, inputs: dict[str, torch.Tensor]) -> None:
    """Re-raise the ValueError ``exc`` of compiled op ``op`` as its typed exception when a kernel status caused it
    (argument errors, which carry no status, propagate unchanged). ``inputs``: the op's tensors by argument name."""
    if any(t.device.type == "meta" for t in inputs.values()):
        raise exc  # a fake kernel's argument error: no kernel ran, so there is no status
    kind, argument, index = last_status()
    if kind == "ok":
        raise exc
    raise from_status(op, kind, argument, index, inputs.get(argument)) from exc


def first_index(mask: torch.Tensor) -> int:
    """The first True entry of a boolean [N] mask (the lowest failing particle, as the kernels report it)."""
    return int(torch.nonzero(mask)[0])
