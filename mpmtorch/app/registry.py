"""What the command-line apps can build, read off the library: materials, shapes, solvers, loss terms, control modes.

Each table maps the name a config uses (``material=snow``, ``shape@scene.body=star``, ``optim=adam``, the loss term
keys) to the library class or factory its option file names with ``_target_``. The config schemas
(:mod:`mpmtorch.app.config`) and the tests take their lists of kinds from here, so a kind is named once.
"""

from __future__ import annotations

import inspect
import re
from typing import Callable

from ..control import controls as _controls
from ..control import losses as _losses
from ..control.mass_control import MassControl
from ..control.material_control import MaterialControl
from ..control.solvers import Algorithm1, JointOptimizer
from ..physics.materials import Material, TorchStress
from ..shapes import meshes as _meshes
from ..shapes import primitives as _shp
from ..shapes import solids as _solids
from ..shapes.images import image_shape
from ..shapes.pointcloud_io import load_particles

# The F control every option of the `control` group builds (a partial: the horizon and particle count come at run
# time).
F_CONTROL_TARGET = "mpmtorch.control.FControl.every"


def target_name(obj: Callable) -> str:
    """The dotted path ``hydra.utils.instantiate`` resolves to ``obj`` (``mpmtorch.physics.materials.Snow``)."""
    return f"{obj.__module__}.{obj.__qualname__}"


def _snake(name: str) -> str:
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


def _subclasses(cls: type) -> list[type]:
    out = []
    for sub in cls.__subclasses__():
        out.append(sub)
        out.extend(_subclasses(sub))
    return out


def materials() -> dict[str, type]:
    """The library's configurable materials by option name: the snake-case class name (``fixed_corotated``,
    ``neo_hookean``, ``fluid``, ``snow``) or a class's own ``config_name`` (``stvk``). Every Material subclass
    defined in mpmtorch.physics counts, except ``TorchStress``, which needs a callable rather than a config."""
    from ..physics import materials_stvk  # noqa: F401  (defines a subclass: the README's extension example)

    return {getattr(c, "config_name", None) or _snake(c.__name__): c for c in _subclasses(Material)
            if c.__module__.startswith("mpmtorch.physics.") and c is not TorchStress}


# Regions of the plane (factories returning a Shape); `holes` is the disk with holes of the report's genus scenes.
SHAPES: dict[str, Callable] = {
    "disk": _shp.disk,
    "ring": _shp.ring,
    "holes": _shp.disk_with_holes,
    "star": _shp.star,
    "heart": _shp.heart,
    "rectangle": _shp.rectangle,
    "text": _shp.text,
    "image": image_shape,
}
# Regions of space (factories returning a Solid), for a 3D simulation (sim.dim=3): the built-in solids, the inside of
# a closed triangle mesh file and the voxels of a 3D point-cloud file.
SOLIDS: dict[str, Callable] = {
    "sphere": _solids.sphere,
    "box": _solids.box,
    "torus": _solids.torus,
    "capsule": _solids.capsule,
    "cylinder": _solids.cylinder,
    "mesh": _meshes.mesh_solid,
    "cloud": _meshes.cloud_solid,
}
assert not set(SOLIDS) & set(SHAPES), "a shape name is both 2D and 3D"


def shape_dim(name: str):
    """The dimension of shape ``name``: 2 (registry.SHAPES), 3 (registry.SOLIDS), None (a particle file: its own)."""
    return 2 if name in SHAPES else 3 if name in SOLIDS else None


# Bodies that are a particle set rather than a region (scene.body only).
PARTICLE_SETS: dict[str, Callable] = {"file": load_particles}


JOINT_KINDS = JointOptimizer.KINDS


def solvers() -> dict[str, type]:
    """``algorithm1`` (the report's Algorithm 1) and one joint optimizer per torch optimizer JointOptimizer knows."""
    return {"algorithm1": Algorithm1, **{kind: JointOptimizer for kind in JOINT_KINDS}}


def loss_terms() -> dict[str, type]:
    """The loss terms of mpmtorch.control.losses, by their ``name`` (the key a term has in the ``loss`` group)."""
    return {obj.name: obj for _, obj in inspect.getmembers(_losses, inspect.isclass)
            if obj.__module__ == _losses.__name__ and isinstance(getattr(obj, "name", None), str)}


CONTROL_MODES = _controls.CONTROL_MODES

# The control kinds the app composes (`controls=[F,material,mass]`), by kind; each kind's options live in its own
# config node (CONTROL_OPTIONS), built as a partial completed at run time with what its signature asks for.
CONTROL_KINDS: dict[str, type] = {"F": _controls.FControl, "material": MaterialControl, "mass": MassControl}
CONTROL_OPTIONS: dict[str, str] = {"F": "control", "material": "material_control", "mass": "mass_control"}
