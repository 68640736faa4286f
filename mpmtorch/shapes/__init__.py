"""Shapes: analytic and image shapes, particle sampling, point-cloud files.

``from mpmtorch import shapes; shapes.disk(...)`` reaches the primitives directly.
"""

from .primitives import *  # noqa: F401,F403
from .primitives import __all__ as _primitives_all

__all__ = list(_primitives_all)
