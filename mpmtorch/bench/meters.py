"""The meters every benchmark and study shares: bytes autograd saves for backward, and wall / CPU time.

``SavedBytes`` counts the unique storages (deduplicated by data_ptr) of every tensor autograd saves while it is
active (torch.autograd.graph.saved_tensors_hooks): the memory a rollout with gradients keeps for its backward.
Transient scratch inside a kernel (the grids the fused substep rebuilds in its backward) is not in it.
"""

from __future__ import annotations

import json
import statistics
import time
from typing import Callable

import torch

__all__ = ["SavedBytes", "median_ms", "print_rows", "time_ms"]


class SavedBytes:
    """Unique storage bytes (``nbytes``) and number (``count``, with repeats) of the tensors autograd saves while
    this context is active. Use as ``with SavedBytes() as saved: ...``; the counts grow over repeated entries."""

    def __init__(self):
        self.count = 0
        self.storages: dict[tuple, int] = {}  # (device type, data_ptr, nbytes) -> nbytes

    def add(self, t: torch.Tensor) -> None:
        """Count ``t``'s storage too (e.g. an op's outputs, which live until the backward as well)."""
        if t.device.type != "meta":  # fake tensors (torch.compile tracing) own no memory
            s = t.untyped_storage()
            self.storages[(t.device.type, s.data_ptr(), s.nbytes())] = s.nbytes()

    def _pack(self, t: torch.Tensor) -> torch.Tensor:
        self.count += 1
        self.add(t)
        return t

    @property
    def nbytes(self) -> int:
        return sum(self.storages.values())

    def __enter__(self) -> "SavedBytes":
        self._ctx = torch.autograd.graph.saved_tensors_hooks(self._pack, lambda t: t)
        self._ctx.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._ctx.__exit__(*exc)


def time_ms(fn: Callable[[], object]) -> tuple[float, float]:
    """Wall-clock and process-CPU milliseconds (all threads summed) of one call of ``fn``."""
    w, c = time.perf_counter(), time.process_time()
    fn()
    return (time.perf_counter() - w) * 1e3, (time.process_time() - c) * 1e3


def median_ms(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Median wall-clock and median process-CPU milliseconds (all threads summed) of ``repeats`` calls of ``fn``."""
    if repeats < 1:
        raise ValueError(f"median_ms: repeats must be >= 1, got {repeats}")
    times = [time_ms(fn) for _ in range(repeats)]
    return statistics.median(t[0] for t in times), statistics.median(t[1] for t in times)


def print_rows(rows: list, as_json: bool, format_table: Callable[[list], str]) -> None:
    """A benchmark's result on stdout: one JSON object per row (``--json``), else ``format_table(rows)``."""
    if as_json:
        for r in rows:
            print(json.dumps(r))
    else:
        print(format_table(rows))
