"""Batching rules of the compiled ops, so ``torch.func.vmap`` (and ``vmap(grad(...))``) runs through them.

The ops' autograd is one C++ registration (csrc/autograd.cpp) whose backward calls the registered backward ops, so
``torch.func.grad`` works through them as through any built-in op; what vmap needs is a rule per op for the
FuncTorchBatched key, for the forward ops and the backward ops alike (``vmap(grad(f))`` runs the backward ops on
batched cotangents). Registered with ``torch.library.register_vmap`` by :func:`register`.

The rules, by what an op computes:
  - kirchhoff_stress (and its backward): per particle, so a batch of B is one call over B N particles (exact).
  - substep and substep_elastic (and their backward ops): mapped onto the batched-scene layout (mpmtorch.BatchedScenes): the B copies of the
    scene are laid back to back along axis 0 of one grid with ``tiles`` multiplied by B, their positions shifted by
    b res[0] dx; one kernel call per step for the whole batch. Agrees with a loop to round-off (the shifted
    positions round in the last bits).
  - p2g, g2p, p2g_mass (and their backward ops): a loop over the batch (their outputs are grids, used mostly by
    losses, once per rollout).
Arguments that are not batched are expanded (not copied per example where avoidable).
"""

from __future__ import annotations

import torch

__all__ = ["register"]


def _batched(args, in_dims, B: int):
    """Every tensor argument with its batch dimension first, unbatched ones expanded to B (others as given)."""
    out = []
    for a, d in zip(args, in_dims):
        if not isinstance(a, torch.Tensor):
            out.append(a)
        elif d is None:
            out.append(a.unsqueeze(0).expand(B, *a.shape))
        else:
            out.append(a.movedim(d, 0))
    return out


def _flat(t: torch.Tensor) -> torch.Tensor:
    """[B, N, ...] -> [B N, ...], contiguous (the ops' layout)."""
    return t.reshape(t.shape[0] * t.shape[1], *t.shape[2:]).contiguous()


def _unflat(t: torch.Tensor, B: int) -> torch.Tensor:
    return t.reshape(B, t.shape[0] // B, *t.shape[1:])


def _loop_rule(op, n_tensors: int):
    """A rule that calls ``op`` once per batch entry and stacks the results (outputs batched along dim 0)."""

    def rule(info, in_dims, *args):
        B = info.batch_size
        args = _batched(args, in_dims, B)
        outs = [op(*[a[i].contiguous() if k < n_tensors else a for k, a in enumerate(args)]) for i in range(B)]
        if isinstance(outs[0], tuple):
            return tuple(torch.stack(o) for o in zip(*outs)), (0,) * len(outs[0])
        return torch.stack(outs), 0

    return rule


def _stress_rule(op, n_tensors: int):
    """Per-particle ops: a batch is one call over the flattened particles."""

    def rule(info, in_dims, *args):
        B = info.batch_size
        args = _batched(args, in_dims, B)
        out = op(*[_flat(a) if k < n_tensors else a for k, a in enumerate(args)])
        if isinstance(out, tuple):
            return tuple(_unflat(o, B) for o in out), (0,) * len(out)
        return _unflat(out, B), 0

    return rule


def _tiled_rule(op, n_tensors: int, x_index: int, shift_outputs: tuple[int, ...]):
    """The substep ops: B scenes laid back to back along axis 0 (BatchedScenes' layout), one call for the batch.

    Schema tail after the tensors: origin, dx, res, order, dt, gravity, drag, mass_threshold, wall_kind,
    wall_band, clamp, tiles. ``x_index``: the position argument (shifted by b res[0] dx); ``shift_outputs``: the
    outputs that are positions (shifted back)."""

    def rule(info, in_dims, *args):
        B = info.batch_size
        args = _batched(args, in_dims, B)
        tensors, tail = args[:n_tensors], list(args[n_tensors:])
        if len(tail) == 11:  # tiles left at its schema default (the dispatcher drops trailing defaults)
            tail.append(1)
        dx, res, tiles = tail[1], list(tail[2]), tail[11]
        x = tensors[x_index]
        shift = torch.zeros(B, 1, x.shape[-1], dtype=x.dtype, device=x.device)
        shift[:, 0, 0] = torch.arange(B, dtype=x.dtype, device=x.device) * (res[0] * dx)
        tensors = [_flat(t + shift) if k == x_index else _flat(t) for k, t in enumerate(tensors)]
        tail[2] = [B * res[0], *res[1:]]
        tail[11] = B * tiles
        out = op(*tensors, *tail)
        out = tuple(_unflat(o, B) for o in out)
        out = tuple(o - shift if k in shift_outputs else o for k, o in enumerate(out))
        return out, (0,) * len(out)

    return rule


def register() -> None:
    """Register the batching rules (called once by mpmtorch/__init__ after the extension loaded)."""
    ops = torch.ops.mpmtorch
    rules = {
        "kirchhoff_stress": _stress_rule(ops.kirchhoff_stress.default, 4),
        "kirchhoff_stress_backward": _stress_rule(ops.kirchhoff_stress_backward.default, 5),
        "substep": _tiled_rule(ops.substep.default, 7, x_index=0, shift_outputs=(0,)),
        "substep_backward": _tiled_rule(ops.substep_backward.default, 13, x_index=6, shift_outputs=()),
        "substep_elastic": _tiled_rule(ops.substep_elastic.default, 9, x_index=0, shift_outputs=(0,)),
        "substep_elastic_backward": _tiled_rule(ops.substep_elastic_backward.default, 15, x_index=6,
                                                shift_outputs=()),
        "p2g": _loop_rule(ops.p2g.default, 6),
        "p2g_backward": _loop_rule(ops.p2g_backward.default, 8),
        "g2p": _loop_rule(ops.g2p.default, 2),
        "g2p_backward": _loop_rule(ops.g2p_backward.default, 4),
        "p2g_mass": _loop_rule(ops.p2g_mass.default, 2),
        "p2g_mass_backward": _loop_rule(ops.p2g_mass_backward.default, 3),
    }
    for name, rule in rules.items():
        torch.library.register_vmap(f"mpmtorch::{name}", rule)
