"""Facts about the B-spline stencils shared by the ops, the reference twins and the simulator."""

from __future__ import annotations

SPLINE_ORDERS = (2, 3)


def width(order: int) -> int:
    """Nodes per axis of the stencil: 3 for the quadratic, 4 for the cubic B-spline."""
    if order not in SPLINE_ORDERS:
        raise ValueError(f"spline order must be 2 (quadratic) or 3 (cubic), got {order!r}")
    return order + 1


def margins(order: int) -> tuple[float, float]:
    """(low, high) margins in cells: a particle's stencil fits the grid iff low <= xi < res - high, xi = (x - origin)/dx."""
    width(order)
    return (0.5, 1.5) if order == 2 else (1.0, 2.0)


def inertia_inv_scale(order: int) -> float:
    """D^-1 = scale / dx^2 (4 for quadratic, 3 for cubic)."""
    width(order)
    return 4.0 if order == 2 else 3.0
