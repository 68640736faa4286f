"""Building the layers' objects from a config: shapes, particles, simulator, losses, controls, solver.

Each object is ``hydra.utils.instantiate`` of its option's ``_target_`` (a partial completed here where it needs
run-time arguments: the particle count, horizon, dtype, target point cloud), less the keys the app reads itself.
"""

from __future__ import annotations

import inspect
import os
from typing import Optional

import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from ..shapes import primitives as shp
from ..shapes import solids as sol
from ..control.controls import ControlSchedule, Controls
from ..physics.grid import Grid, Walls
from ..control.losses import CompositeLoss, WeightedTerm
from ..physics.particles import Particles
from ..physics.simulator import Simulator
from ..physics.stability import cfl_dt
from ..shapes.images import image_colors
from . import registry
from .config import PARTICLE_KEYS, SOLVER_APP_KEYS, TERM_APP_KEYS

# Keys of a shape option the app reads itself (its name, the split); the rest are arguments of its factory.
SHAPE_APP_KEYS = ("shape", "split_gap")

DTYPES = {"float32": torch.float32, "float64": torch.float64}


def make_device(name: str, backend: str = "compiled") -> torch.device:
    """The torch device of ``sim.device`` (cpu | cuda); cuda is refused with the reason where it cannot run."""
    if name not in ("cpu", "cuda"):
        raise ValueError(f"sim.device must be one of ['cpu', 'cuda'], got {name!r}")
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"sim.device=cuda: no CUDA device is available to this torch ({torch.__version__}, "
                             f"CUDA build {torch.version.cuda}); use sim.device=cpu")
        if backend == "compiled" and not torch._C._dispatch_has_kernel_for_dispatch_key("mpmtorch::substep", "CUDA"):
            raise ValueError("sim.device=cuda: mpmtorch was built without CUDA kernels; rebuild it with CUDA, or use "
                             "sim.backend=reference or sim.device=cpu")
    return torch.device(name)


def make_grid(sim_cfg) -> Grid:
    """The unit square (sim.dim=2) or the unit cube (sim.dim=3) with ``sim.n_cells`` cells per axis."""
    n = int(sim_cfg.n_cells)
    return Grid.cube(n) if int(sim_cfg.get("dim", 2)) == 3 else Grid.square(n)


def _build(node, app_keys=(), **kwargs):
    """``instantiate`` of a config node (resolved, less ``app_keys``), with ``kwargs`` for run-time arguments."""
    plain = OmegaConf.to_container(node, resolve=True) if not isinstance(node, dict) else dict(node)
    for k in app_keys:
        plain.pop(k, None)
    for key in ("path", "source"):  # file arguments (a particle, image or point-cloud file; a mesh's source)
        if isinstance(plain.get(key), str):
            plain[key] = os.path.expanduser(plain[key])
    # _convert_=all: the library gets lists and dicts, not OmegaConf containers.
    return instantiate(plain, _convert_="all", **kwargs)


def make_shape(s):
    """A Shape (2D) or Solid (3D, registry.SOLIDS) from a shape option (not for shape=file, which is a particle set),
    split in two if s.split_gap > 0."""
    if s["shape"] == "file":
        raise ValueError("make_shape: shape 'file' is a particle set, not a region")
    shape = _build(s, SHAPE_APP_KEYS)
    gap = float(s.get("split_gap", 0.0))
    if isinstance(shape, sol.Solid):
        return split_solid(shape, gap, solid_center(shape)[0]) if gap > 0 else shape
    return split_shape(shape, gap, float(s["center"][0])) if gap > 0 else shape


def solid_center(solid: sol.Solid) -> list[float]:
    """The centre of a solid's bounding box: where the app cuts, scales and frames it."""
    b = solid.bbox
    return [0.5 * (b[a] + b[a + 3]) for a in range(3)]


def split_solid(solid: sol.Solid, gap: float, cut_x: float) -> sol.Solid:
    """``solid`` cut by the plane x = cut_x, the part at x < cut_x moved by -gap/2 along x, the rest by +gap/2."""
    half = 0.5 * gap
    shift = torch.tensor([half, 0.0, 0.0], dtype=torch.float64)

    def inside(p: torch.Tensor) -> torch.Tensor:
        d = shift.to(p.device)
        left = (p[:, 0] < cut_x - half) & solid.contains(p + d)
        right = (p[:, 0] >= cut_x + half) & solid.contains(p - d)
        return left | right

    b = solid.bbox
    return sol.Solid(inside, (b[0] - half, b[1], b[2], b[3] + half, b[4], b[5]), solid.volume,
                     f"split({solid.name}, gap={gap:g})")


def scaled_solid(solid: sol.Solid, center, scale: float, offset) -> sol.Solid:
    """``solid`` scaled by ``scale`` about ``center`` and moved by ``offset``: x -> c + scale (x - c) + offset."""
    c = torch.tensor([float(v) for v in center], dtype=torch.float64)
    o = torch.tensor([float(v) for v in offset], dtype=torch.float64)

    def inside(p: torch.Tensor) -> torch.Tensor:
        return solid.contains(c.to(p.device) + (p - c.to(p.device) - o.to(p.device)) / scale)

    b = solid.bbox
    lo = [float(c[a] + scale * (b[a] - c[a]) + o[a]) for a in range(3)]
    hi = [float(c[a] + scale * (b[a + 3] - c[a]) + o[a]) for a in range(3)]
    volume = None if solid.volume is None else solid.volume * scale ** 3
    return sol.Solid(inside, (*lo, *hi), volume, f"scaled({solid.name}, {scale:g})")


def split_shape(shape: shp.Shape, gap: float, cut_x: float) -> shp.Shape:
    """``shape`` cut by the vertical line x = cut_x, its left half moved by -gap/2 and its right half by +gap/2.

    Returned in the identity frame (center 0, size 2: normalized and world coordinates coincide)."""
    half = 0.5 * gap

    def inside(x: torch.Tensor) -> torch.Tensor:
        left = (x[:, 0] < cut_x - half) & shape.contains(x + torch.tensor([half, 0.0], dtype=x.dtype))
        right = (x[:, 0] >= cut_x + half) & shape.contains(x - torch.tensor([half, 0.0], dtype=x.dtype))
        return left | right

    xmin, ymin, xmax, ymax = shape.bbox
    return shp.Shape(inside, (0.0, 0.0), 2.0, (xmin - half, ymin, xmax + half, ymax), unit_area=shape.area,
                     name=f"split({shape.name}, gap={gap:g})")


def make_particles(scene_cfg, material_cfg, grid: Grid, dtype: torch.dtype, seed: int) -> Particles:
    body = scene_cfg.body
    if body.shape == "file":
        p = _build(body, SHAPE_APP_KEYS).particles
        return Particles(x=p.x.to(dtype), mass=p.mass.to(dtype), vol=p.vol.to(dtype),
                         E=torch.full_like(p.mass.to(dtype), float(material_cfg.E)),
                         nu=torch.full_like(p.mass.to(dtype), float(material_cfg.nu)),
                         material=torch.zeros_like(p.material), v=None if p.v is None else p.v.to(dtype),
                         F=None if p.F is None else p.F.to(dtype), C=None if p.C is None else p.C.to(dtype))
    sample = sol.sample_particles_3d if grid.dim == 3 else shp.sample_particles
    p = sample(make_shape(body), grid.dx, ppc=scene_cfg.ppc, jitter=scene_cfg.jitter, seed=seed,
               density=scene_cfg.density, E=material_cfg.E, nu=material_cfg.nu, dtype=dtype)
    if any(float(v) != 0.0 for v in scene_cfg.velocity):
        p.v = torch.tensor(list(scene_cfg.velocity), dtype=dtype).expand(p.n, grid.dim).clone()
    if scene_cfg.get("color", False):
        p.color = picture_colors(body, p.x).to(dtype)
    return p


def picture_colors(image_cfg, x: torch.Tensor) -> torch.Tensor:
    """RGB [N, 3] of an image shape option's picture at points x [N, 2], placed as the shape places its mask."""
    if image_cfg["shape"] != "image":
        raise ValueError(f"colours come from a picture: shape {image_cfg['shape']!r} is not an image")
    return image_colors(os.path.expanduser(str(image_cfg.path)), x, center=list(image_cfg.center),
                        size=list(image_cfg.size), threshold=float(image_cfg.threshold), invert=bool(image_cfg.invert),
                        mode=str(image_cfg.mode))


def make_material(material_cfg):
    """The material object of a material option (E and nu are per-particle: :func:`make_particles` takes them)."""
    return _build(material_cfg, PARTICLE_KEYS)


def make_simulator(sim_cfg, material_cfg, grid: Grid, particles: Particles) -> Simulator:
    walls = Walls.all(sim_cfg.walls, int(sim_cfg.wall_band)) if sim_cfg.walls != "none" else Walls.none()
    # sim.dt = null: the CFL step of the particles as they start (their initial velocity included).
    dt = sim_cfg.dt if sim_cfg.dt is not None else cfl_dt(
        particles.E.detach(), particles.nu.detach(), (particles.mass / particles.vol).detach(), grid.dx,
        particles.v, cfl=sim_cfg.cfl)
    return Simulator(grid, [make_material(material_cfg)], dt=float(dt), gravity=list(sim_cfg.gravity),
                     drag=float(sim_cfg.drag), walls=walls, order=int(sim_cfg.order),
                     out_of_domain=sim_cfg.out_of_domain, backend=sim_cfg.backend, dt_policy="warn")


def target_region(target_cfg):
    """The target Shape (a Solid in 3D): ``region``, or for kind=body ``region`` (the body's shape) scaled about its
    centre by ``scale`` and moved by ``offset``."""
    r = target_cfg.region
    if registry.shape_dim(r.shape) == 3:
        solid = make_shape(r)
        if getattr(target_cfg, "kind", "region") == "body":
            solid = scaled_solid(solid, region_center(target_cfg), float(target_cfg.scale), list(target_cfg.offset))
        return solid
    if getattr(target_cfg, "kind", "region") == "body":
        scale, offset = float(target_cfg.scale), [float(v) for v in target_cfg.offset]
        moved = {"center": [float(r.center[0]) + offset[0], float(r.center[1]) + offset[1]],
                 "size": [scale * float(v) for v in r.size], "split_gap": scale * float(r.split_gap)}
        r = OmegaConf.merge(OmegaConf.to_container(r, resolve=True), moved)
    return make_shape(r)


def make_target_points(target_cfg, grid: Grid, dtype: torch.dtype, seed: int,
                       body: Optional[Particles] = None, refine: int = 1) -> tuple[torch.Tensor, torch.Tensor, shp.Shape]:
    """Target positions [M, 2], masses [M] (unit density) and the target Shape (see :func:`target_region`).

    Without ``body``: the lattice points of the target Shape at ``target.ppc`` points per cell of the grid refined
    ``refine`` times (report §6.2: a finer target grid compares against a target sampled as finely, so thin features
    the simulation lattice misses are there to match); with target.mass_from_image each point weighs the ink of its
    pixel. With ``body`` and
    target_cfg.kind=body: the body's particles mapped one-to-one, x -> c + scale (x - c) + offset (c the centre of
    ``region``, which is the body's shape), so M = N and row p is particle p's target (the position loss)."""
    if body is not None and getattr(target_cfg, "kind", "region") == "body":
        scale, offset = float(target_cfg.scale), [float(v) for v in target_cfg.offset]
        c = torch.tensor(region_center(target_cfg), dtype=dtype)
        x = c + scale * (body.x.detach().to("cpu", dtype) - c) + torch.tensor(offset, dtype=dtype)
        # Each point carries its particle's mass over the density (make_loss multiplies the density back): the
        # mapped body weighs what the body weighs.
        return x, body.vol.detach().to("cpu", dtype).clone(), target_region(target_cfg)
    region = target_region(target_cfg)
    dx = grid.dx / int(refine)
    sample = sol.sample_points_3d if grid.dim == 3 else shp.sample_points
    x = sample(region, dx, ppc=target_cfg.ppc, seed=seed, dtype=dtype)
    if x.shape[0] == 0:
        raise ValueError(f"target {target_cfg.region.shape!r} holds no lattice point at this resolution; make it "
                         f"larger or raise sim.n_cells")
    mass = torch.full((x.shape[0],), (dx * dx * dx if grid.dim == 3 else dx * dx) / target_cfg.ppc, dtype=dtype)
    if target_cfg.get("mass_from_image", False):
        ink = 1.0 - picture_colors(target_cfg.region, x).to(dtype).mean(1)
        mass = mass * ink.clamp_min(1e-3)
    return x, mass, region


def region_center(target_cfg) -> list[float]:
    """The centre a kind=body target scales about: the region's ``center`` (2D), its bounding box's centre (3D)."""
    r = target_cfg.region
    if registry.shape_dim(r.shape) == 3:
        return solid_center(make_shape(OmegaConf.merge(r, {"split_gap": 0.0})))
    return [float(v) for v in r.center]


def target_refine(loss_cfg) -> int:
    """The finest ``target_refine`` of the loss terms in use (the target point cloud is sampled at that density)."""
    return max([int(loss_cfg[n].get("target_refine", 1)) for n in loss_cfg if float(loss_cfg[n].weight) > 0] + [1])


def make_target_colors(target_cfg, target_x: torch.Tensor) -> Optional[torch.Tensor]:
    """RGB [M, 3] of an image target's picture at the target points, None for other targets."""
    r = target_cfg.region
    if getattr(target_cfg, "kind", "region") != "region" or r.get("shape") != "image":
        return None
    return picture_colors(r, target_x).to(target_x.dtype)


def make_loss(loss_cfg, grid: Grid, particles: Particles, target_x, target_mass, order: int, backend: str,
              density: float = 1.0, controls: Optional[Controls] = None,
              target_color: Optional[torch.Tensor] = None) -> CompositeLoss:
    """The weighted terms of ``loss_cfg`` with weight > 0. Each term's partial gets the run-time arguments its
    signature asks for: target_x [M, 2], target_mass [M] (times the density), target_color [M, 3] (image targets),
    grid (refined by its ``target_refine``), mass [N] of the particles (with a mass control among ``controls``:
    its ``final_mass``, a callable), body_x [N, 2] and color [N, 3] of the particles, order, backend."""
    mass = particles.mass
    for c in (controls or ()):
        if callable(getattr(c, "final_mass", None)):
            mass = c.final_mass
    runtime = {"target_x": target_x, "target_mass": target_mass * density, "mass": mass, "order": order,
               "backend": backend, "body_x": particles.x, "color": particles.color, "target_color": target_color}
    terms = []
    for name in loss_cfg:
        term = loss_cfg[name]
        if float(term.weight) <= 0:
            continue
        partial = _build(term, TERM_APP_KEYS)
        refine = int(term.get("target_refine", 1))
        args = {**runtime, "grid": grid.refined(refine)}
        wanted = inspect.signature(partial).parameters
        bound = getattr(partial, "keywords", {})
        terms.append(WeightedTerm(partial(**{k: v for k, v in args.items() if k in wanted and k not in bound}),
                                  float(term.weight)))
    return CompositeLoss(terms)


def make_controls(control_cfg, steps: int, particles: Particles) -> ControlSchedule:
    """Neutral F controls every ``stride`` steps of the horizon, for the particles' count, dtype and device."""
    controls = _build(control_cfg)(steps=steps, n=particles.n, dtype=particles.dtype, device=particles.x.device,
                                   requires_grad=False, dim=particles.x.shape[1])
    # mode=set: the neutral control at step 0 is the particles' own F (a body started from a previous run's state).
    if control_cfg.mode == "set" and particles.F is not None and 0 in controls.controls:
        controls.controls[0] = particles.F.detach().clone()
    return controls


def make_control_set(cfg, steps: int, particles: Particles) -> Controls:
    """The controls ``cfg.controls`` names (registry.CONTROL_KINDS), optimized together: F from ``cfg.control``
    (:func:`make_controls`), the others from their option nodes (registry.CONTROL_OPTIONS), each partial completed
    with what its signature asks for of (steps, E0, nu0, mass0, requires_grad)."""
    runtime = {"steps": steps, "E0": particles.E.detach(), "nu0": particles.nu.detach(),
               "mass0": particles.mass.detach(), "requires_grad": False}
    items = []
    for kind in cfg.controls:
        node = cfg[registry.CONTROL_OPTIONS[kind]]
        if kind == "F":
            items.append(make_controls(node, steps, particles))
            continue
        partial = _build(node)
        wanted = inspect.signature(partial).parameters
        bound = getattr(partial, "keywords", {})
        kwargs = {k: v for k, v in runtime.items() if k in wanted and k not in bound}
        items.append(partial(**kwargs))
    return Controls(items)


def make_solver(optim_cfg):
    return _build(optim_cfg, SOLVER_APP_KEYS)
