"""Shapes: analytic and image shapes (2D), solids and meshes (3D), particle sampling, point-cloud files.

``from mpmtorch import shapes; shapes.disk(...)`` reaches the 2D primitives directly, ``shapes.sphere(...)``,
``shapes.mesh_solid(...)`` the 3D ones.
"""

from .primitives import *  # noqa: F401,F403
from .primitives import __all__ as _primitives_all
from .solids import *  # noqa: F401,F403
from .solids import __all__ as _solids_all
from .meshes import *  # noqa: F401,F403
from .meshes import __all__ as _meshes_all

__all__ = list(_primitives_all) + list(_solids_all) + list(_meshes_all)
