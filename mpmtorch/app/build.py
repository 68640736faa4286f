"""Building the layers' objects from a config: shapes, particles, simulator, losses, controls, solver."""

from __future__ import annotations

import os
from typing import Optional

import torch
from omegaconf import OmegaConf

from ..shapes import primitives as shp
from ..control.controls import ControlSchedule, neutral_control
from ..physics.grid import Grid, Walls
from ..shapes.images import image_shape
from ..control.losses import CompositeLoss, DeformationPenalty, GridMassLoss, PositionLoss, VelocityPenalty, WeightedTerm
from ..physics.materials import FixedCorotated, Fluid, NeoHookean, Snow
from ..control.solvers import Algorithm1, JointOptimizer
from ..physics.particles import Particles
from ..shapes.pointcloud_io import load_particles
from ..physics.simulator import Simulator
from ..physics.stability import cfl_dt

DTYPES = {"float32": torch.float32, "float64": torch.float64}


def make_grid(sim_cfg) -> Grid:
    return Grid.square(int(sim_cfg.n_cells))


def make_shape(s) -> shp.Shape:
    """A Shape from a ShapeConfig (not for shape=file, which is a particle set), split in two if s.split_gap > 0."""
    shape = _base_shape(s)
    return split_shape(shape, float(s.split_gap), float(s.center[0])) if s.split_gap > 0 else shape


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


def _base_shape(s) -> shp.Shape:
    center, size = list(s.center), list(s.size)
    if s.shape == "disk":
        return shp.disk(center, size)
    if s.shape == "ring":
        return shp.ring(center, size, inner_ratio=s.inner_ratio)
    if s.shape == "holes":
        return shp.disk_with_holes(center, size, holes=int(s.holes))
    if s.shape == "star":
        return shp.star(center, size, points=int(s.points), inner_ratio=s.inner_ratio)
    if s.shape == "heart":
        return shp.heart(center, size)
    if s.shape in ("square", "rectangle"):
        return shp.rectangle(center, size)
    if s.shape == "text":
        return shp.text(s.text, center, size)
    if s.shape == "image":
        return image_shape(os.path.expanduser(s.image), center, size, threshold=s.threshold, invert=s.invert)
    raise ValueError(f"make_shape: shape {s.shape!r} is not a region")


def make_particles(scene_cfg, material_cfg, grid: Grid, dtype: torch.dtype, seed: int) -> Particles:
    body = scene_cfg.body
    if body.shape == "file":
        loaded = load_particles(os.path.expanduser(body.file))
        p = loaded.particles
        return Particles(x=p.x.to(dtype), mass=p.mass.to(dtype), vol=p.vol.to(dtype),
                         E=torch.full_like(p.mass.to(dtype), float(material_cfg.E)),
                         nu=torch.full_like(p.mass.to(dtype), float(material_cfg.nu)),
                         material=torch.zeros_like(p.material), v=None if p.v is None else p.v.to(dtype),
                         F=None if p.F is None else p.F.to(dtype), C=None if p.C is None else p.C.to(dtype))
    p = shp.sample_particles(make_shape(body), grid.dx, ppc=scene_cfg.ppc, jitter=scene_cfg.jitter, seed=seed,
                             density=scene_cfg.density, E=material_cfg.E, nu=material_cfg.nu, dtype=dtype)
    if any(float(v) != 0.0 for v in scene_cfg.velocity):
        p.v = torch.tensor(list(scene_cfg.velocity), dtype=dtype).expand(p.n, 2).clone()
    return p


def make_material(material_cfg):
    kind = material_cfg.kind
    if kind == "fixed_corotated":
        return FixedCorotated()
    if kind == "neo_hookean":
        return NeoHookean()
    if kind == "fluid":
        return Fluid()
    if kind == "snow":
        return Snow(material_cfg.theta_c, material_cfg.theta_s, material_cfg.hardening)
    raise ValueError(f"make_material: unknown material.kind {kind!r}")


def make_simulator(sim_cfg, material_cfg, grid: Grid, particles: Particles) -> Simulator:
    walls = Walls.all(sim_cfg.walls, int(sim_cfg.wall_band)) if sim_cfg.walls != "none" else Walls.none()
    # sim.dt = null: the CFL step of the particles as they start (their initial velocity included).
    dt = sim_cfg.dt if sim_cfg.dt is not None else cfl_dt(
        particles.E.detach(), particles.nu.detach(), (particles.mass / particles.vol).detach(), grid.dx,
        particles.v, cfl=sim_cfg.cfl)
    return Simulator(grid, [make_material(material_cfg)], dt=float(dt), gravity=list(sim_cfg.gravity),
                     drag=float(sim_cfg.drag), walls=walls, order=int(sim_cfg.order),
                     out_of_domain=sim_cfg.out_of_domain, backend=sim_cfg.backend, dt_policy="warn")


def target_region(target_cfg) -> shp.Shape:
    """The target Shape: ``region``, or for kind=body ``region`` (the body's shape) scaled about its centre by
    ``scale`` and moved by ``offset``."""
    r = target_cfg.region
    if getattr(target_cfg, "kind", "region") == "body":
        scale, offset = float(target_cfg.scale), [float(v) for v in target_cfg.offset]
        moved = {"center": [float(r.center[0]) + offset[0], float(r.center[1]) + offset[1]],
                 "size": [scale * float(v) for v in r.size], "split_gap": scale * float(r.split_gap)}
        r = OmegaConf.merge(OmegaConf.to_container(r, resolve=True), moved)
    return make_shape(r)


def make_target_points(target_cfg, grid: Grid, dtype: torch.dtype, seed: int,
                       body: Optional[Particles] = None) -> tuple[torch.Tensor, torch.Tensor, shp.Shape]:
    """Target positions [M, 2], masses [M] (unit density) and the target Shape (see :func:`target_region`).

    Without ``body``: the lattice points of the target Shape (the scene's lattice). With ``body`` and
    target_cfg.kind=body: the body's particles mapped one-to-one, x -> c + scale (x - c) + offset (c the centre of
    ``region``, which is the body's shape), so M = N and row p is particle p's target (the position loss)."""
    if body is not None and getattr(target_cfg, "kind", "region") == "body":
        scale, offset = float(target_cfg.scale), [float(v) for v in target_cfg.offset]
        c = torch.tensor([float(v) for v in target_cfg.region.center], dtype=dtype)
        x = c + scale * (body.x.detach().to(dtype) - c) + torch.tensor(offset, dtype=dtype)
        # Each point carries its particle's mass over the density (make_loss multiplies the density back): the
        # mapped body weighs what the body weighs.
        return x, body.vol.detach().to(dtype).clone(), target_region(target_cfg)
    region = target_region(target_cfg)
    x = shp.sample_points(region, grid.dx, ppc=target_cfg.ppc, seed=seed, dtype=dtype)
    if x.shape[0] == 0:
        raise ValueError(f"target {target_cfg.region.shape!r} holds no lattice point at this resolution; make it "
                         f"larger or raise sim.n_cells")
    mass = torch.full((x.shape[0],), grid.dx * grid.dx / target_cfg.ppc, dtype=dtype)
    return x, mass, region


def make_loss(loss_cfg, grid: Grid, particles: Particles, target_x, target_mass, order: int, backend: str,
              density: float = 1.0) -> CompositeLoss:
    terms = []
    if loss_cfg.grid_mass > 0:
        g = grid.refined(int(loss_cfg.target_refine))
        terms.append(WeightedTerm(GridMassLoss(target_x, target_mass * density, g, particles.mass,
                                               penalty=loss_cfg.penalty, order=order, backend=backend),
                                  float(loss_cfg.grid_mass)))
    if loss_cfg.position > 0:
        terms.append(WeightedTerm(PositionLoss(target_x), float(loss_cfg.position)))
    if loss_cfg.velocity > 0:
        terms.append(WeightedTerm(VelocityPenalty(particles.mass), float(loss_cfg.velocity)))
    if loss_cfg.deformation > 0:
        terms.append(WeightedTerm(DeformationPenalty(), float(loss_cfg.deformation)))
    return CompositeLoss(terms)


def make_controls(control_cfg, steps: int, particles: Particles) -> ControlSchedule:
    ctrl = {}
    for t in range(0, steps, int(control_cfg.stride)):
        ctrl[t] = neutral_control(particles.n, control_cfg.mode, particles.dtype,
                                  F=particles.F if control_cfg.mode == "set" and t == 0 else None)
    return ControlSchedule(ctrl, control_cfg.mode)


def make_solver(optim_cfg):
    if optim_cfg.algorithm == "algorithm1":
        return Algorithm1(step_size=optim_cfg.step_size, normalized=optim_cfg.normalized, shrink=optim_cfg.shrink,
                          max_trials=optim_cfg.max_trials, armijo=optim_cfg.armijo, tol=optim_cfg.tol,
                          max_iterations=optim_cfg.max_iterations, on_nonfinite=optim_cfg.on_nonfinite)
    return JointOptimizer(optim_cfg.algorithm, lr=optim_cfg.lr, max_iterations=optim_cfg.max_iterations,
                          tol=optim_cfg.tol, patience=optim_cfg.patience, clip_grad_norm=optim_cfg.clip_grad_norm,
                          on_nonfinite=optim_cfg.on_nonfinite)
