"""Typed (structured) configs of the command-line apps: one schema per option, registered in Hydra's ConfigStore.

Every option file of ``mpmtorch/configs/`` names the library class or factory it builds with ``_target_`` and is
merged onto its schema, so a misspelled key or a value of the wrong type fails while composing, naming it. Groups
whose options differ in their knobs (a shape, a material, a solver) have one schema per option, stored in the
ConfigStore under ``schema/<group>/<option>`` and named first in the option file's defaults list; groups whose
options only differ in values (sim, control, loss, logging, scene, target) have one schema, the field type in
:class:`MorphConfig`. :func:`validate` then refuses keys added with ``+`` and values still missing (``???``) and checks
ranges; its ``ConfigError`` names the key.

The kinds (which materials, shapes, solvers, loss terms, control modes exist) come from :mod:`.registry`.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import os
import typing
from dataclasses import dataclass, field
from typing import Any, List, Optional

from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf

from . import registry
from .registry import target_name

TARGET_KINDS = ("region", "body")
WALLS = ("none", "slip", "sticky")
BACKENDS = ("compiled", "reference")
DTYPES = ("float32", "float64")
DEVICES = ("cpu", "cuda")
OUT_OF_DOMAIN = ("clamp", "error")
NONFINITE = ("skip", "stop")
# Beyond these a run cannot work (a grid or horizon that cannot be allocated, masses whose squares under/overflow
# in the losses, a CFL step that underflows): refused with the key instead of failing deep inside.
MAX_CELLS = 4096
MAX_CELLS_3D = 256  # 257^3 nodes: ~17 million, the most a 3D grid of this CPU build holds in reasonable memory
MAX_STEPS = 10_000_000
DENSITY_RANGE = (1e-30, 1e30)
MAX_SPEED = 1e100


class ConfigError(ValueError):
    """A config value is out of range or inconsistent, or a key is unknown; the message names the key."""


# ------------------------------------------------------------------------------------------------------------ shapes


@dataclass
class RegionConfig:
    """A region of the unit domain: ``_target_`` a factory ``(center, size, ...) -> Shape``; ``shape`` its name in
    :data:`registry.SHAPES` (choose another with ``shape@scene.body=NAME`` / ``shape@target.region=NAME``)."""

    _target_: str = MISSING
    shape: str = MISSING
    center: List[float] = field(default_factory=lambda: [0.5, 0.5])
    size: List[float] = field(default_factory=lambda: [0.4, 0.4])  # world units (width, height)
    # > 0: cut the shape along the vertical line through `center` and move the halves this far apart (world units),
    # a body broken in two (report Figs. 1 and 6). Applied by the app, not an argument of the factory.
    split_gap: float = 0.0


@dataclass
class DiskConfig(RegionConfig):
    _target_: str = target_name(registry.SHAPES["disk"])
    shape: str = "disk"


@dataclass
class RingConfig(RegionConfig):
    _target_: str = target_name(registry.SHAPES["ring"])
    shape: str = "ring"
    inner_ratio: float = 0.5  # inner / outer radius


@dataclass
class HolesConfig(RegionConfig):
    _target_: str = target_name(registry.SHAPES["holes"])
    shape: str = "holes"
    holes: int = 2  # genus
    hole_ratio: Optional[float] = None  # hole radius / disk radius; null: the library's default for `holes`
    ring_ratio: Optional[float] = None  # radius of the circle the holes sit on / disk radius


@dataclass
class StarConfig(RegionConfig):
    _target_: str = target_name(registry.SHAPES["star"])
    shape: str = "star"
    points: int = 5
    inner_ratio: float = 0.45  # inner / outer radius


@dataclass
class HeartConfig(RegionConfig):
    _target_: str = target_name(registry.SHAPES["heart"])
    shape: str = "heart"


@dataclass
class RectangleConfig(RegionConfig):
    _target_: str = target_name(registry.SHAPES["rectangle"])
    shape: str = "rectangle"


@dataclass
class TextConfig(RegionConfig):
    _target_: str = target_name(registry.SHAPES["text"])
    shape: str = "text"
    string: str = "MPM"
    font: Optional[str] = None  # a TrueType/OpenType path; null: the first font found
    size: List[float] = field(default_factory=lambda: [0.8, 0.3])


@dataclass
class ImageConfig(RegionConfig):
    _target_: str = target_name(registry.SHAPES["image"])
    shape: str = "image"
    path: str = MISSING  # a PNG/JPEG/GIF (~ is expanded)
    threshold: float = 0.5
    invert: bool = False
    mode: str = "auto"  # which channel is the mask: auto, alpha, luminance


@dataclass
class ParticleFileConfig:
    """A body that is a particle set: an npz written by mpmtorch (e.g. a previous run's final.npz). scene.body only."""

    _target_: str = target_name(registry.PARTICLE_SETS["file"])
    shape: str = "file"
    path: str = MISSING  # ~ is expanded


@dataclass
class SolidConfig:
    """A region of the unit cube for a 3D simulation (sim.dim=3): ``_target_`` a factory returning a Solid, its
    arguments the option's keys (world units). The app places a split, a scaled body and the pictures by the centre
    of the solid's bounding box."""

    _target_: str = MISSING
    shape: str = MISSING
    # > 0: cut the solid by the plane x = its bounding box's centre and move the halves this far apart along x.
    split_gap: float = 0.0


@dataclass
class SphereConfig(SolidConfig):
    _target_: str = target_name(registry.SOLIDS["sphere"])
    shape: str = "sphere"
    center: List[float] = field(default_factory=lambda: [0.5, 0.5, 0.5])
    radius: float = 0.2


@dataclass
class BoxConfig(SolidConfig):
    _target_: str = target_name(registry.SOLIDS["box"])
    shape: str = "box"
    center: List[float] = field(default_factory=lambda: [0.5, 0.5, 0.5])
    size: List[float] = field(default_factory=lambda: [0.3, 0.3, 0.3])  # edge lengths (x, y, z)


@dataclass
class TorusConfig(SolidConfig):
    _target_: str = target_name(registry.SOLIDS["torus"])
    shape: str = "torus"
    center: List[float] = field(default_factory=lambda: [0.5, 0.5, 0.5])
    major_radius: float = 0.2
    minor_radius: float = 0.08  # < major_radius: a ring with a hole (genus 1)
    axis: str = "z"  # the axis through the hole


@dataclass
class CapsuleConfig(SolidConfig):
    _target_: str = target_name(registry.SOLIDS["capsule"])
    shape: str = "capsule"
    a: List[float] = field(default_factory=lambda: [0.35, 0.5, 0.5])  # the ends of its axis
    b: List[float] = field(default_factory=lambda: [0.65, 0.5, 0.5])
    radius: float = 0.1


@dataclass
class CylinderConfig(SolidConfig):
    _target_: str = target_name(registry.SOLIDS["cylinder"])
    shape: str = "cylinder"
    center: List[float] = field(default_factory=lambda: [0.5, 0.5, 0.5])
    radius: float = 0.15
    height: float = 0.3
    axis: str = "z"


@dataclass
class MeshConfig(SolidConfig):
    """The inside of a closed triangle mesh file (PLY, OBJ, STL, ... through trimesh), voxelized."""

    _target_: str = target_name(registry.SOLIDS["mesh"])
    shape: str = "mesh"
    source: str = MISSING  # the mesh file (~ is expanded); ${mpmtorch_data:blob.ply} is the shipped one
    center: List[float] = field(default_factory=lambda: [0.5, 0.5, 0.5])
    size: float = 0.5  # the longest side of its bounding box (world units)
    voxel_res: int = 64  # voxels along the longest side: the resolution of the inside test


@dataclass
class CloudConfig(SolidConfig):
    """The voxels of side ``voxel`` that hold a point of a 3D point-cloud file (PLY, CSV, XYZ, NPY, NPZ)."""

    _target_: str = target_name(registry.SOLIDS["cloud"])
    shape: str = "cloud"
    path: str = MISSING  # ~ is expanded
    voxel: float = 0.03  # world units, after placing; about the cloud's point spacing there
    center: Optional[List[float]] = field(default_factory=lambda: [0.5, 0.5, 0.5])  # null: where the file puts it
    size: Optional[float] = 0.5  # the longest side of its bounding box; null: the file's


REGION_SCHEMAS = {cls.shape: cls for cls in (DiskConfig, RingConfig, HolesConfig, StarConfig, HeartConfig,
                                             RectangleConfig, TextConfig, ImageConfig)}
SOLID_SCHEMAS = {cls.shape: cls for cls in (SphereConfig, BoxConfig, TorusConfig, CapsuleConfig, CylinderConfig,
                                            MeshConfig, CloudConfig)}
BODY_SCHEMAS = {**REGION_SCHEMAS, **SOLID_SCHEMAS, "file": ParticleFileConfig}
assert set(REGION_SCHEMAS) == set(registry.SHAPES), "a shape of registry.SHAPES has no schema"
assert set(SOLID_SCHEMAS) == set(registry.SOLIDS), "a solid of registry.SOLIDS has no schema"


@dataclass
class SceneConfig:
    body: Any = MISSING  # a shape option (the `shape` group) placed here by the scene file
    ppc: float = 4.0  # particles per grid cell
    jitter: float = 0.0
    density: float = 1.0
    velocity: List[float] = field(default_factory=lambda: [0.0, 0.0])
    color: bool = False  # particles carry the colour of the body's picture (an image body; report §6.5)


@dataclass
class TargetConfig:
    """kind=region: the target is ``region`` sampled on the lattice. kind=body: the target is the body mapped
    one-to-one, x -> c + scale (x - c) + offset with c the centre of ``region``, which must then be the body's shape
    (target=scaled_body sets ``region: ${scene.body}``); the position loss needs this kind (report Fig. 3)."""

    region: Any = MISSING  # a shape option (the `shape` group) placed here by the target file
    ppc: float = 4.0
    kind: str = "region"
    scale: float = 1.0  # kind=body
    offset: List[float] = field(default_factory=lambda: [0.0, 0.0])  # kind=body, world units
    # An image target: each target point weighs the ink (1 - luminance) of its pixel, so dark regions are heavy
    # (compare with loss=density; report §6.6).
    mass_from_image: bool = False


# --------------------------------------------------------------------------------------------------------- materials


@dataclass
class MaterialConfig:
    """A built-in material: ``_target_`` its class. E and nu are per-particle (they go to the particles, not to the
    class); every other key is an argument of the class."""

    _target_: str = MISSING
    E: float = 100.0
    nu: float = 0.3


# Keys of a material option the particles take; the rest are constructor arguments.
PARTICLE_KEYS = ("E", "nu")


def _material_schema(cls: type) -> type:
    """A schema for material ``cls``: MaterialConfig plus one field per constructor argument (its type and default
    read off the signature), so a new library material is configurable without a hand-written schema."""
    own_init = "__init__" in vars(cls)  # the others take nn.Module's (*args, **kwargs): no arguments of their own
    hints = typing.get_type_hints(cls.__init__) if own_init else {}
    extra = []
    for p in list(inspect.signature(cls.__init__).parameters.values())[1:] if own_init else []:
        if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD) or p.default is inspect.Parameter.empty:
            continue
        extra.append((p.name, hints.get(p.name, Any), field(default=p.default)))
    return dataclasses.make_dataclass(f"{cls.__name__}Config",
                                      [("_target_", str, field(default=target_name(cls)))] + extra,
                                      bases=(MaterialConfig,), namespace={"__module__": __name__})


MATERIAL_SCHEMAS = {name: _material_schema(cls) for name, cls in registry.materials().items()}


# ------------------------------------------------------------------------------------------------------- simulation


@dataclass
class SimConfig:
    dim: int = 2  # 2: the unit square (2D shapes), 3: the unit cube (3D solids; sim=small3d)
    n_cells: int = 32  # cells per axis of the unit square (cube)
    steps: int = 60
    dt: Optional[float] = None  # None: cfl * the CFL estimate
    cfl: float = 0.5
    gravity: List[float] = field(default_factory=lambda: [0.0, 0.0])
    drag: float = 0.0
    walls: str = "slip"
    wall_band: int = 3
    order: int = 2
    backend: str = "compiled"
    dtype: str = "float64"
    device: str = "cpu"  # cpu | cuda (refused, with the reason, on a machine without a CUDA device)
    out_of_domain: str = "clamp"
    checkpoint_every: int = 0
    threads: Optional[int] = None


@dataclass
class ControlConfig:
    """The F control: a partial of ``_target_`` completed at run time with the horizon, particle count and dtype
    (``every(stride, steps, n, mode, dtype, device, requires_grad)``)."""

    _target_: str = registry.F_CONTROL_TARGET
    _partial_: bool = True
    mode: str = "add"
    stride: int = 10


@dataclass
class MaterialControlConfig:
    """The material-parameter control (``controls`` names ``material``): per-particle E = E0 exp(b tanh(s/b)) and
    nu in ``nu_range``, set every ``stride`` steps and held (mpmtorch.control.MaterialControl)."""

    _target_: str = target_name(registry.CONTROL_KINDS["material"].every)
    _partial_: bool = True
    stride: int = 10
    # Bound on |log(E / E0)|: a stiffer body needs a smaller dt (this keeps dt from the initial E within CFL 1).
    max_log_ratio: Optional[float] = 1.0
    nu_range: List[float] = field(default_factory=lambda: [-0.95, 0.495])
    # One normalized Algorithm 1 step moves s by step_size * step_scale (optim.normalize_per_kind); 1: as far as F.
    step_scale: float = 1.0


@dataclass
class MassControlConfig:
    """The mass control (``controls`` names ``mass``): per-particle m = m0 exp(b tanh(s/b)), with the total kept
    (a softmax) if ``conserve`` (mpmtorch.control.MassControl)."""

    _target_: str = target_name(registry.CONTROL_KINDS["mass"].every)
    _partial_: bool = True
    stride: int = 0  # 0: one control at step 0, held for the whole horizon
    conserve: bool = True
    max_log_ratio: Optional[float] = 3.0
    step_scale: float = 1.0  # as material_control.step_scale


# ------------------------------------------------------------------------------------------------------------ losses


@dataclass
class TermConfig:
    """One loss term: a partial of ``_target_`` completed at run time with what it needs of (target_x, target_mass,
    grid, mass, order, backend); ``weight`` 0 leaves it out (it then costs nothing)."""

    _target_: str = MISSING
    _partial_: bool = True
    weight: float = 0.0


@dataclass
class GridMassTermConfig(TermConfig):
    _target_: str = target_name(registry.loss_terms()["grid_mass"])
    weight: float = 1.0
    penalty: float = 1.0  # weight of nodes where the target is empty (report §7.2); 1: no penalty grid
    normalize: bool = True
    target_refine: int = 1  # compare on the simulation grid refined this many times (report §6.2); an app key


@dataclass
class PositionTermConfig(TermConfig):
    _target_: str = target_name(registry.loss_terms()["position"])


@dataclass
class VelocityTermConfig(TermConfig):
    _target_: str = target_name(registry.loss_terms()["velocity"])


@dataclass
class DeformationTermConfig(TermConfig):
    _target_: str = target_name(registry.loss_terms()["deformation"])


@dataclass
class DensityTermConfig(TermConfig):
    _target_: str = target_name(registry.loss_terms()["density"])
    penalty: float = 1.0
    normalize: bool = True
    target_refine: int = 1


@dataclass
class OTPositionTermConfig(TermConfig):
    """Position loss against any target point cloud, matched by optimal transport (report §6.1)."""

    _target_: str = target_name(registry.loss_terms()["ot_position"])
    method: str = "auto"  # emd (exact), sinkhorn (entropic), auto (exact up to exact_max points per side)
    reg: float = 0.01  # entropic regularization, relative to the mean squared distance
    rematch_every: int = 0  # re-match every that many iterations; 0: once at the start
    exact_max: int = 2000


@dataclass
class ColorTermConfig(TermConfig):
    """Colour grid loss against an image target's colours (report §6.5); needs scene.color=true."""

    _target_: str = target_name(registry.loss_terms()["color"])
    penalty: float = 1.0
    target_refine: int = 1


# Keys of a loss term the app reads itself; the rest are constructor arguments.
TERM_APP_KEYS = ("weight", "target_refine")


@dataclass
class LossConfig:
    """The loss terms by name (registry.loss_terms()); the total is the weighted sum of those with weight > 0."""

    grid_mass: GridMassTermConfig = field(default_factory=GridMassTermConfig)
    position: PositionTermConfig = field(default_factory=PositionTermConfig)
    velocity: VelocityTermConfig = field(default_factory=VelocityTermConfig)
    deformation: DeformationTermConfig = field(default_factory=DeformationTermConfig)
    density: DensityTermConfig = field(default_factory=DensityTermConfig)
    ot_position: OTPositionTermConfig = field(default_factory=OTPositionTermConfig)
    color: ColorTermConfig = field(default_factory=ColorTermConfig)


assert {f.name for f in dataclasses.fields(LossConfig)} == set(registry.loss_terms()), "a loss term has no schema"


# -------------------------------------------------------------------------------------------------------- optimizers


@dataclass
class SolverConfig:
    _target_: str = MISSING
    algorithm: str = MISSING  # the option's name in registry.solvers(); an app key (hparams, tables)
    max_iterations: int = 10
    tol: float = 1e-3
    on_nonfinite: str = "skip"


@dataclass
class Algorithm1Config(SolverConfig):
    _target_: str = target_name(registry.solvers()["algorithm1"])
    algorithm: str = "algorithm1"
    step_size: float = 0.5
    normalized: bool = True
    # With several control kinds (controls=[F,mass]): normalize each kind's gradient on its own, so every kind moves
    # by the step size in its own parametrization (false: one norm over all of them, the largest gradient dominates).
    normalize_per_kind: bool = True
    shrink: float = 0.5
    max_trials: int = 8
    armijo: float = 1e-4
    # Optional early stop, not convergence (which is a temporal iteration with no accepted step): stop when an
    # iteration lowers the loss by less than this (relative). null: off, run to convergence or max_iterations.
    early_stop_rel_tol: Optional[float] = None
    tol: Optional[float] = None  # the old name of early_stop_rel_tol


@dataclass
class JointConfig(SolverConfig):
    _target_: str = target_name(registry.solvers()[registry.JOINT_KINDS[0]])
    algorithm: str = registry.JOINT_KINDS[0]
    kind: str = "${.algorithm}"  # the torch optimizer: follows `algorithm`
    lr: float = 0.05
    patience: int = 5
    clip_grad_norm: Optional[float] = None
    lbfgs_history: int = 10
    lbfgs_max_eval: int = 20


SOLVER_SCHEMAS = {name: Algorithm1Config if name == "algorithm1" else JointConfig for name in registry.solvers()}
# Keys of an optim option the app reads itself; the rest are constructor arguments.
SOLVER_APP_KEYS = ("algorithm",)


@dataclass
class LoggingConfig:
    tensorboard: bool = True
    image_every: int = 1
    video: bool = True
    fps: int = 20
    frames_every: int = 2
    render_px: int = 128
    # Views of every frame (animation, TensorBoard images), side by side: mass | points | ellipses
    # (mpmtorch.app.pictures.RENDER_KINDS).
    render: List[str] = field(default_factory=lambda: ["mass"])
    mp4: bool = True  # also write animation.mp4 where imageio-ffmpeg or moviepy<2 is installed
    progress: bool = True


@dataclass
class MorphConfig:
    scene: SceneConfig = field(default_factory=SceneConfig)
    target: TargetConfig = field(default_factory=TargetConfig)
    material: Any = MISSING  # a material option (schema/material/<name>)
    sim: SimConfig = field(default_factory=SimConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    # The controls optimized together, by kind (registry.CONTROL_KINDS): F (options in `control`), material
    # (`material_control`), mass (`mass_control`); e.g. controls=[F,material] or controls=[material].
    controls: List[str] = field(default_factory=lambda: ["F"])
    material_control: MaterialControlConfig = field(default_factory=MaterialControlConfig)
    mass_control: MassControlConfig = field(default_factory=MassControlConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: Any = MISSING  # an optim option (schema/optim/<name>)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    run_name: str = "morph"
    output_root: str = "outputs"
    seed: int = 0
    resume: bool = False
    overwrite: bool = False
    chain: int = 1  # extend the animation: optimize this many times, each from the previous final state
    init_from: Optional[str] = None  # a previous run directory whose final state starts this one
    # Overrides of `target.region` for chained optimizations 2, 3, ... (keys of its shape); empty: the same target.
    chain_targets: List[Any] = field(default_factory=list)


@dataclass
class SimulateConfig:
    scene: SceneConfig = field(default_factory=SceneConfig)
    material: Any = MISSING
    sim: SimConfig = field(default_factory=SimConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    controls_from: Optional[str] = None  # a morph run directory (or its controls.pt) whose controls to apply
    set_F: Optional[List[float]] = None  # F of every particle at step 0, row-major: 4 entries in 2D, 9 in 3D (Fig. 2)
    run_name: str = "simulate"
    output_root: str = "outputs"
    seed: int = 0
    overwrite: bool = False


# -------------------------------------------------------------------------------------------------------- validation


def _check(cond: bool, key: str, msg: str) -> None:
    if not cond:
        raise ConfigError(f"config key '{key}': {msg}")


def check_keys(node, key: str = "") -> None:
    """Refuse keys a node's schema does not have (Hydra lets ``+key=value`` add them to a structured config) and
    mandatory values left unset (``???``), naming the key."""
    if isinstance(node, DictConfig):
        schema = OmegaConf.get_type(node)
        if dataclasses.is_dataclass(schema):
            known = [f.name for f in dataclasses.fields(schema)]
            for k in node.keys():
                _check(k in known, f"{key}.{k}".lstrip("."), f"is not a key of {schema.__name__} (keys: "
                       f"{', '.join(known)}); was it added with '+'?")
        for k in node.keys():
            sub = f"{key}.{k}".lstrip(".")
            _check(not OmegaConf.is_missing(node, k), sub, "must be given (it is ??? in the config)")
            if not OmegaConf.is_interpolation(node, k):
                check_keys(node._get_node(k), sub)
    elif isinstance(node, ListConfig):
        for i in range(len(node)):
            if not OmegaConf.is_interpolation(node, i) and not OmegaConf.is_missing(node, i):
                check_keys(node._get_node(i), f"{key}[{i}]")


def _target_of(node) -> str:
    return str(node.get("_target_", ""))


def _group_hint(key: str) -> str:
    """The config group that picks the shape at ``key`` (scene / target), for messages."""
    return "scene" if key.startswith("scene") else "target"


def dimension_mismatch(name: str, shape_dim: int, dim: int, key: str) -> str:
    """The sentence that refuses a 2D shape in a 3D simulation and the other way round."""
    group = _group_hint(key)
    if dim == 3:
        example = "sphere" if group == "scene" else "torus"
        return (f"{name!r} is a 2D shape but the simulation is 3D (sim.dim=3); choose a 3D shape "
                f"({', '.join(registry.SOLIDS)}; e.g. {group}={example}) or a 2D simulation (sim=small)")
    example = "disk" if group == "scene" else "ring"
    return (f"{name!r} is a 3D solid but the simulation is 2D (sim.dim={dim}); choose a 2D shape "
            f"({', '.join(registry.SHAPES)}; e.g. {group}={example}) or a 3D simulation (sim=small3d)")


def validate_solid(s, key: str) -> None:
    """Range checks of a 3D shape option (registry.SOLIDS)."""
    for k in ("center", "a", "b"):
        if s.get(k) is not None:
            _check(len(s[k]) == 3, f"{key}.{k}", f"needs 3 entries (x, y, z), got {list(s[k])}")
    for k in ("radius", "major_radius", "minor_radius", "height", "voxel"):
        if k in s:
            _check(s[k] > 0, f"{key}.{k}", f"must be positive, got {s[k]}")
    if s.shape == "box":
        _check(len(s["size"]) == 3 and all(v > 0 for v in s["size"]), f"{key}.size",
               f"needs 3 positive edge lengths (x, y, z), got {list(s['size'])}")
    elif s.get("size") is not None:
        _check(s["size"] > 0, f"{key}.size", f"must be positive, got {s['size']}")
    if s.shape == "torus":
        _check(s.minor_radius < s.major_radius, f"{key}.minor_radius",
               f"must be smaller than major_radius ({s.major_radius}), or the torus has no hole; got {s.minor_radius}")
    if "axis" in s:
        _check(s.axis in ("x", "y", "z"), f"{key}.axis", f"must be x, y or z, got {s.axis!r}")
    if "voxel_res" in s:
        _check(2 <= s.voxel_res <= 256, f"{key}.voxel_res", f"must be in [2, 256], got {s.voxel_res}")
    _check(s.split_gap >= 0, f"{key}.split_gap", f"must be >= 0, got {s.split_gap}")


def validate_shape(s, key: str, body: bool = False, dim: int = 2) -> None:
    """Range checks of a shape option; ``body`` allows a particle file (shape=file); ``dim`` is the simulation's
    dimension (sim.dim), which a shape's must match (a particle file's is checked when it is read)."""
    kinds = BODY_SCHEMAS if body else {**REGION_SCHEMAS, **SOLID_SCHEMAS}
    name = s.get("shape")
    _check(name in kinds, f"{key}.shape", f"must be one of {list(kinds)}, got {name!r}"
           + ("" if body or name != "file" else " (a particle file is a body, not a region)"))
    factories = {**registry.SHAPES, **registry.SOLIDS, **registry.PARTICLE_SETS}
    factory = factories[name]
    known = {target_name(f) for f in factories.values()}
    # A user's own factory is welcome; a built-in one must be the shape the name says.
    _check(_target_of(s) not in known or _target_of(s) == target_name(factory), f"{key}.shape",
           f"is {name!r} but _target_ is {_target_of(s)}; choose the shape with shape@{key}={name}")
    if name == "file":
        return
    shape_dim = registry.shape_dim(name)
    _check(shape_dim == dim, key, dimension_mismatch(name, shape_dim, dim, key))
    if dim == 3:
        validate_solid(s, key)
        return
    _check(len(s.center) == 2 and len(s.size) == 2, key, "center and size need 2 entries each")
    _check(all(v > 0 for v in s.size), f"{key}.size", f"must be positive, got {list(s.size)}")
    _check(s.split_gap >= 0, f"{key}.split_gap", f"must be >= 0, got {s.split_gap}")
    if "holes" in s:
        _check(s.holes >= 0, f"{key}.holes", "must be >= 0")
    if "inner_ratio" in s:
        _check(0 < s.inner_ratio < 1, f"{key}.inner_ratio", "must be in (0, 1)")
    if "points" in s:
        _check(s.points >= 3, f"{key}.points", "must be >= 3")
    if "threshold" in s:
        _check(0 <= s.threshold <= 1, f"{key}.threshold", "must be in [0, 1]")


def validate_common(cfg) -> None:
    """Unknown keys, unset values and range checks of what morph and simulate share (after Hydra's type checks)."""
    check_keys(cfg)
    sim, mat = cfg.sim, cfg.material
    _check(sim.dim in (2, 3), "sim.dim", f"must be 2 or 3, got {sim.dim}")
    D = int(sim.dim)
    # First the body's dimension: a 2D scene on a 3D grid (or the other way) is the mistake to name, not the
    # entry counts it then gets wrong.
    validate_shape(cfg.scene.body, "scene.body", body=True, dim=D)
    cap = MAX_CELLS if D == 2 else MAX_CELLS_3D
    _check(8 <= sim.n_cells <= cap, "sim.n_cells", f"must be in [8, {cap}] for a {D}D grid, got {sim.n_cells:.3g}")
    _check(1 <= sim.steps <= MAX_STEPS, "sim.steps", f"must be in [1, {MAX_STEPS:.0e}], got {sim.steps:.3g}")
    _check(sim.dt is None or sim.dt > 0, "sim.dt", f"must be positive or null, got {sim.dt}")
    _check(0 < sim.cfl <= 1, "sim.cfl", f"must be in (0, 1], got {sim.cfl}")
    _check(len(sim.gravity) == D, "sim.gravity", f"needs {D} entries (one per axis of the {D}D grid), got "
           f"{list(sim.gravity)}")
    _check(sim.drag >= 0, "sim.drag", "must be >= 0")
    _check(sim.walls in WALLS, "sim.walls", f"must be one of {list(WALLS)}, got {sim.walls!r}")
    _check(0 <= sim.wall_band <= sim.n_cells // 4, "sim.wall_band", "must be in [0, n_cells / 4]")
    _check(sim.order in (2, 3), "sim.order", f"must be 2 or 3, got {sim.order}")
    _check(sim.backend in BACKENDS, "sim.backend", f"must be one of {list(BACKENDS)}, got {sim.backend!r}")
    _check(sim.dtype in DTYPES, "sim.dtype", f"must be one of {list(DTYPES)}, got {sim.dtype!r}")
    _check(sim.device in DEVICES, "sim.device", f"must be one of {list(DEVICES)}, got {sim.device!r}")
    _check(sim.out_of_domain in OUT_OF_DOMAIN, "sim.out_of_domain", f"must be one of {list(OUT_OF_DOMAIN)}")
    _check(sim.checkpoint_every >= 0, "sim.checkpoint_every", "must be >= 0")
    _check(sim.threads is None or sim.threads >= 1, "sim.threads", "must be >= 1 or null")
    _check(mat.E > 0, "material.E", f"must be positive, got {mat.E}")
    _check(-1 < mat.nu < 0.5, "material.nu", f"must be in (-1, 0.5), got {mat.nu}")
    if _target_of(mat) == target_name(registry.materials().get("snow", object)):
        _check(0 < mat.theta_c < 1, "material.theta_c", f"must be in (0, 1), got {mat.theta_c}")
        _check(mat.theta_s > 0, "material.theta_s", f"must be positive, got {mat.theta_s}")
    _check(cfg.control.mode in registry.CONTROL_MODES, "control.mode",
           f"must be one of {list(registry.CONTROL_MODES)}, got {cfg.control.mode!r}")
    _check(cfg.control.stride >= 1, "control.stride", f"must be >= 1, got {cfg.control.stride}")
    _check(cfg.scene.ppc > 0, "scene.ppc", "must be positive")
    _check(0 <= cfg.scene.jitter <= 1, "scene.jitter", "must be in [0, 1]")
    _check(DENSITY_RANGE[0] <= cfg.scene.density <= DENSITY_RANGE[1], "scene.density",
           f"must be in [{DENSITY_RANGE[0]:.0e}, {DENSITY_RANGE[1]:.0e}] (squared masses in the losses under/overflow "
           f"beyond), got {cfg.scene.density:.3g}")
    # All zeros (at rest) has no dimension: [0, 0] is welcome on a 3D grid (e.g. scene=file's default).
    at_rest = all(v == 0 for v in cfg.scene.velocity)
    _check((len(cfg.scene.velocity) == D or at_rest) and all(math.isfinite(v) and abs(v) <= MAX_SPEED for v in cfg.scene.velocity),
           "scene.velocity", f"needs {D} finite entries of magnitude <= {MAX_SPEED:.0e} (the CFL step of a faster body "
           f"underflows to 0), got {list(cfg.scene.velocity)}")
    _check(not cfg.scene.get("color", False) or cfg.scene.body.shape == "image", "scene.color",
           "colours come from the body's picture: scene.color=true needs an image body (scene=image)")
    lg = cfg.logging
    _check(lg.image_every >= 1 and lg.frames_every >= 1 and lg.fps >= 1, "logging", "image_every, frames_every and "
           "fps must be >= 1")
    _check(16 <= lg.render_px <= 2048, "logging.render_px", "must be in [16, 2048]")
    kinds = ("mass", "points", "ellipses")  # mpmtorch.app.pictures.RENDER_KINDS
    _check(len(lg.render) >= 1 and all(k in kinds for k in lg.render), "logging.render",
           f"each entry must be one of {list(kinds)} (several at once are drawn side by side), got {list(lg.render)}")
    _check(D == 2 or "ellipses" not in lg.render, "logging.render", "the F ellipses are a 2D picture; a 3D run "
           "draws mass (three projected views) and points (lit particles): logging.render=[mass] or [mass,points]")


# Loss terms that say how to arrive, not where: a loss needs another term besides them.
PENALTY_TERMS = ("velocity", "deformation")


def validate_controls(cfg) -> None:
    """The ``controls`` list and the options of the kinds it names."""
    kinds = registry.CONTROL_KINDS
    names = list(cfg.controls)
    _check(len(names) >= 1, "controls", f"needs at least one control kind of {list(kinds)}")
    _check(len(set(names)) == len(names), "controls", f"names a kind twice: {names}")
    for name in names:
        _check(name in kinds, "controls", f"unknown control kind {name!r}; known: {list(kinds)}")
    mc = cfg.material_control
    _check(mc.stride >= 1, "material_control.stride", f"must be >= 1, got {mc.stride}")
    _check(mc.max_log_ratio is None or mc.max_log_ratio > 0, "material_control.max_log_ratio", "must be > 0 or null")
    _check(len(mc.nu_range) == 2 and -1 < mc.nu_range[0] < mc.nu_range[1] < 0.5, "material_control.nu_range",
           f"must be [lo, hi] with -1 < lo < hi < 0.5, got {list(mc.nu_range)}")
    if "material" in names:
        _check(mc.nu_range[0] < cfg.material.nu < mc.nu_range[1], "material.nu",
               f"must lie inside material_control.nu_range {list(mc.nu_range)}, got {cfg.material.nu}")
    ms = cfg.mass_control
    for key, node in (("material_control", mc), ("mass_control", ms)):
        _check(node.step_scale > 0 and math.isfinite(node.step_scale), f"{key}.step_scale",
               f"must be a finite number > 0 (1: the same normalized step as F), got {node.step_scale}")
    _check(ms.stride >= 0, "mass_control.stride", f"must be >= 0, got {ms.stride}")
    _check(ms.max_log_ratio is None or ms.max_log_ratio > 0, "mass_control.max_log_ratio", "must be > 0 or null")


def chain_target(region, override, key: str):
    """``override`` (a dict of shape keys) merged over the target region; an unknown key is a ConfigError."""
    try:
        return OmegaConf.merge(region, override)
    except Exception as exc:  # omegaconf's ConfigKeyError / ValidationError: name the key in our terms
        bad = getattr(exc, "key", None)
        raise ConfigError(f"config key '{key}{'.' + str(bad) if bad is not None else ''}': "
                          f"{str(exc).splitlines()[0]}") from None


def validate(cfg) -> None:
    """Unknown keys, unset values and range checks of a MorphConfig (after Hydra's type checks)."""
    validate_common(cfg)
    D = int(cfg.sim.dim)
    validate_shape(cfg.target.region, "target.region", dim=D)
    tg = cfg.target
    _check(tg.ppc > 0, "target.ppc", "must be positive")
    _check(tg.kind in TARGET_KINDS, "target.kind", f"must be one of {list(TARGET_KINDS)}, got {tg.kind!r}")
    _check(tg.scale > 0, "target.scale", f"must be positive, got {tg.scale}")
    _check(len(tg.offset) == D, "target.offset", f"needs {D} entries (one per axis), got {list(tg.offset)}")
    if tg.kind == "body":
        _check(cfg.scene.body.shape != "file" and not cfg.init_from, "target.kind",
               "kind=body maps the body one-to-one and pictures it by its shape: it needs a built-in or image "
               "scene.body, not a file or init_from")
        _check(not cfg.chain_targets, "chain_targets", "chain_targets override target.region, which kind=body "
               "does not use")
    for i, override in enumerate(cfg.chain_targets):
        validate_shape(chain_target(tg.region, override, f"chain_targets[{i}]"), f"chain_targets[{i}]", dim=D)
    ls = cfg.loss
    weights = {name: ls[name].weight for name in ls}
    for name, w in weights.items():
        _check(w >= 0, f"loss.{name}.weight", f"must be >= 0, got {w}")
    shape_terms = [n for n in weights if n not in PENALTY_TERMS]
    _check(sum(weights[n] for n in shape_terms) > 0, "loss", f"needs one of {shape_terms} with weight > 0 (the "
           f"penalties {list(PENALTY_TERMS)} alone do not say where to go)")
    for name in ("grid_mass", "density", "color"):
        _check(ls[name].penalty >= 0, f"loss.{name}.penalty", "must be >= 0")
        _check(1 <= ls[name].target_refine <= 8, f"loss.{name}.target_refine", "must be an integer in [1, 8]")
    ot_cfg = ls.ot_position
    _check(ot_cfg.method in ("auto", "emd", "sinkhorn"), "loss.ot_position.method",
           f"must be one of auto, emd, sinkhorn, got {ot_cfg.method!r}")
    _check(ot_cfg.reg > 0, "loss.ot_position.reg", f"must be positive, got {ot_cfg.reg}")
    _check(ot_cfg.rematch_every >= 0, "loss.ot_position.rematch_every", "must be >= 0")
    _check(ot_cfg.exact_max >= 1, "loss.ot_position.exact_max", "must be >= 1")
    if weights["color"] > 0:
        _check(cfg.scene.color, "scene.color", "loss.color needs particles that carry colour: scene.color=true")
        _check(tg.region.shape == "image" and tg.kind == "region", "target.region.shape",
               "loss.color needs an image target (target=image) to take its colours from")
    _check(not tg.mass_from_image or (tg.region.shape == "image" and tg.kind == "region"), "target.mass_from_image",
           "weighs target points by their picture's ink: it needs an image target (target=image)")
    validate_controls(cfg)
    op = cfg.optim
    solvers = registry.solvers()
    _check(op.algorithm in solvers, "optim.algorithm", f"must be one of {list(solvers)}, got {op.algorithm!r}")
    # A user's own solver is welcome; a built-in one must be the solver the name says.
    builtin = {target_name(c) for c in solvers.values()}
    _check(_target_of(op) not in builtin or _target_of(op) == target_name(solvers[op.algorithm]), "optim.algorithm",
           f"is {op.algorithm!r} but _target_ is {_target_of(op)}; choose the solver with optim={op.algorithm}")
    if "kind" in op:
        _check(op.kind == op.algorithm, "optim.kind", f"follows optim.algorithm ({op.algorithm!r}); choose the "
               f"optimizer with optim={op.kind}, got {op.kind!r}")
    _check(op.max_iterations >= 0, "optim.max_iterations", "must be >= 0")
    _check(op.get("tol") is None or op.tol >= 0, "optim.tol", "must be >= 0")
    _check(op.get("early_stop_rel_tol") is None or op.early_stop_rel_tol >= 0, "optim.early_stop_rel_tol",
           "must be null (off) or >= 0")
    _check(op.on_nonfinite in NONFINITE, "optim.on_nonfinite", f"must be one of {list(NONFINITE)}")
    if "step_size" in op:
        _check(op.step_size > 0, "optim.step_size", f"must be positive, got {op.step_size}")
        _check(0 < op.shrink < 1, "optim.shrink", "must be in (0, 1)")
        _check(op.max_trials >= 1, "optim.max_trials", "must be >= 1")
    if "lr" in op:
        _check(op.lr > 0, "optim.lr", f"must be positive, got {op.lr}")
        _check(op.patience >= 1, "optim.patience", "must be >= 1")
    _check(cfg.chain >= 1, "chain", f"must be >= 1, got {cfg.chain}")
    _check(not (cfg.resume and cfg.overwrite), "resume", "resume=true and overwrite=true contradict each other")


# The marker of the config layout: run directories whose config_resolved.yaml names no material `_target_` were
# written before configs instantiated their objects, and their checkpoints' fingerprints hash that older layout.
def check_resumable(out_dir: str) -> None:
    """Refuse to resume a run directory written under the config layout before ``_target_`` (its checkpoints'
    fingerprints hash keys this version no longer has), with a message that says what to do."""
    path = os.path.join(out_dir, "config_resolved.yaml")
    if not os.path.exists(path):
        return
    old = OmegaConf.load(path)
    if OmegaConf.select(old, "material._target_") is None:
        raise ConfigError(f"config key 'resume': {out_dir} was written by an mpmtorch whose configs had no "
                          f"_target_ (material.kind, optim.algorithm, loss.penalty, ...); its checkpoints cannot "
                          f"resume under this layout. Rerun it with overwrite=true, or under another run_name")


def data_path(name: str) -> str:
    """The absolute path of ``name`` in the package's data folder (mpmtorch/data)."""
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data", str(name))
    if not os.path.exists(path):
        raise ConfigError(f"${{mpmtorch_data:{name}}}: no file {name!r} in {os.path.dirname(path)}")
    return path


def register_configs() -> None:
    """Register the schemas with Hydra's ConfigStore (called by the app entry points, not at import)."""
    from hydra.core.config_store import ConfigStore

    # ${mpmtorch_data:NAME}: a file shipped in mpmtorch/data (the pictures of the named experiments).
    OmegaConf.register_new_resolver("mpmtorch_data", data_path, replace=True)
    cs = ConfigStore.instance()
    cs.store(name="morph_schema", node=MorphConfig)
    cs.store(name="simulate_schema", node=SimulateConfig)
    for name, schema in BODY_SCHEMAS.items():
        cs.store(group="schema/shape", name=name, node=schema)
    for name, schema in MATERIAL_SCHEMAS.items():
        cs.store(group="schema/material", name=name, node=schema)
    cs.store(group="schema/optim", name="algorithm1", node=Algorithm1Config)
    cs.store(group="schema/optim", name="joint", node=JointConfig)
