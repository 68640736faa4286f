"""``mpmtorch-morph``: optimize deformation-gradient controls so a body morphs into a target (Hydra app).

    mpmtorch-morph                                   # disk -> ring on a 32-cell grid, Algorithm 1
    mpmtorch-morph experiment=disk_to_ring optim=adam
    mpmtorch-morph ... resume=true                   # continue a killed run from its last checkpoint
    mpmtorch-morph chain=3                           # extend the animation (report §5.4) three times
    mpmtorch-morph -m optim=algorithm1,adam,lbfgs    # a local sweep (hydra/launcher=joblib for parallel jobs)
    mpmtorch-morph experiment=sphere_to_torus3d      # 3D (sim.dim=3): sim=small3d scene=sphere target=torus

Everything lands in the run directory (``outputs/<run_name>`` by default): the resolved config, metrics.json,
controls per stage, initial and final point clouds, animation frames (GIF), and a ``tensorboard`` log directory.
"""

from __future__ import annotations

import os
import time
from dataclasses import replace

import torch
from omegaconf import DictConfig, OmegaConf

from ..control.checkpoint import (CheckpointError, config_fingerprint, load_checkpoint, load_controls_into,
                                  save_checkpoint)
from ..control.solvers import ControlProblem
from ..ops.stencil import margins
from ..shapes.pointcloud_io import check_body, load_particles
from . import build
from . import pictures
from . import pictures3d
from .config import ConfigError, check_resumable, validate
from .entry import hydra_main
from .outputs import RunDirectoryError, guard_run_dir, save_controls, save_state, write_json
from .rundir import RunDirLock, commit
from .tensorboard import TensorBoardLogger

# Keys that do not change the optimization: a checkpoint written under other values of these is still resumable.
# The config hash drops the top-level ones (as it always has, so older checkpoints keep their hash); a resume whose
# hash differs compares the stored config key by key and ignores every key under RESULT_NEUTRAL_KEYS.
NON_PROBLEM_KEYS = ("resume", "overwrite", "logging", "output_root", "run_name")
RESULT_NEUTRAL_KEYS = NON_PROBLEM_KEYS + ("sim.threads",)


class RunFailedError(ValueError):
    """The run finished but did not optimize anything (every trial non-finite, or it never left its start)."""


def _plain(cfg: DictConfig) -> dict:
    return OmegaConf.to_container(cfg, resolve=True)


def _fingerprint(cfg: DictConfig, stage: int, n: int) -> dict:
    plain = _plain(cfg)
    for k in NON_PROBLEM_KEYS:
        plain.pop(k, None)
    return {"config": config_fingerprint(plain), "stage": stage, "n_particles": n, "steps": int(cfg.sim.steps),
            "mode": cfg.control.mode, "stride": int(cfg.control.stride)}


def _checkpoint_path(out_dir: str, stage: int) -> str:
    return os.path.join(out_dir, f"checkpoint_stage{stage}.pt")


def _load_resumable(cfg: DictConfig, out_dir: str, n: int) -> dict:
    """Every checkpoint of the run, verified (checksum, fields, problem) before anything is written: stage -> data."""
    plain = _plain(cfg)
    previous = None
    resolved = os.path.join(out_dir, "config_resolved.yaml")
    if os.path.exists(resolved):
        try:
            previous = OmegaConf.to_container(OmegaConf.load(resolved), resolve=False)
        except Exception:  # unreadable: only the hash comparison remains
            previous = None
    loaded = {}
    for stage in range(1, int(cfg.chain) + 1):
        path = _checkpoint_path(out_dir, stage)
        if os.path.exists(path):
            loaded[stage] = load_checkpoint(path, _fingerprint(cfg, stage, n), config=plain,
                                            ignore=RESULT_NEUTRAL_KEYS, fallback_config=previous)
    if not loaded:
        raise RunDirectoryError(f"resume=true: run directory {out_dir} holds no checkpoint of stages 1 to "
                                f"{int(cfg.chain)}; nothing to resume")
    return loaded


def _stage_target(cfg: DictConfig, stage: int):
    """The target of chained stage ``stage``: ``chain_targets[stage - 2]`` merged over ``target.region``, if given."""
    if stage >= 2 and len(cfg.chain_targets) >= stage - 1:
        target = OmegaConf.to_container(cfg.target, resolve=True)
        target["region"] = OmegaConf.to_container(OmegaConf.merge(target["region"], cfg.chain_targets[stage - 2]))
        return OmegaConf.create(target)
    return cfg.target


def run_morph(cfg: DictConfig, out_dir: str) -> dict:
    """Run a (possibly chained) morph optimization described by ``cfg``, writing into ``out_dir``. Returns metrics.

    The run owns ``out_dir`` while it runs (a second run is refused, see :mod:`.rundir`), and writes nothing into it
    before every check (config, directory state, checkpoints for resume=true) has passed."""
    validate(cfg)
    with RunDirLock(out_dir):
        return _run_morph(cfg, out_dir)


def _run_morph(cfg: DictConfig, out_dir: str) -> dict:
    guard_run_dir(out_dir, cfg.resume, cfg.overwrite)
    if cfg.resume:
        check_resumable(out_dir)
    if cfg.sim.threads:
        torch.set_num_threads(int(cfg.sim.threads))
    torch.manual_seed(int(cfg.seed))
    dtype = build.DTYPES[cfg.sim.dtype]
    grid = build.make_grid(cfg.sim)
    device = build.make_device(cfg.sim.device, cfg.sim.backend)
    if cfg.init_from:
        src = os.path.join(os.path.expanduser(cfg.init_from), "final.npz")
        if not os.path.exists(src):
            raise FileNotFoundError(f"init_from={cfg.init_from}: no final.npz there; point it at a finished morph run")
        particles = _to_dtype(load_particles(src).particles, dtype).to(device)
        check_body(particles, src)
        _check_inside(particles.x, grid, int(cfg.sim.order), "init_from", f"the bodies of {src}")
    else:
        particles = make_body(cfg, grid, dtype).to(device)
    resumed = _load_resumable(cfg, out_dir, particles.n) if cfg.resume else {}
    # Every check has passed: from here on the run writes.
    commit(out_dir, cfg)
    with open(os.path.join(out_dir, "config_resolved.yaml"), "w") as f:
        f.write(OmegaConf.to_yaml(cfg, resolve=True))
    save_state(os.path.join(out_dir, "initial.npz"), particles, particles.initial_state())
    tb = TensorBoardLogger(out_dir, enabled=cfg.logging.tensorboard)
    tb.text("config", OmegaConf.to_yaml(cfg, resolve=True))
    t_start = time.perf_counter()
    stages, global_iter, all_frames = [], 0, []
    body = particles  # target.kind=body maps the body as it starts stage 1, in every stage
    for stage in range(1, int(cfg.chain) + 1):
        result = _run_stage(cfg, out_dir, stage, grid, particles, dtype, tb, global_iter, body, resumed.get(stage))
        stages.append(result["metrics"])
        global_iter += result["metrics"]["iterations"]
        all_frames.extend(result["frames"])
        # Extending the animation (report §5.4): the next stage starts from this stage's final state.
        particles = particles.with_state(result["final_state"])
    metrics = {
        "stages": stages,
        "iterations": sum(s["iterations"] for s in stages),
        "converged": all(s["converged"] for s in stages),
        "stop_reason": stages[-1]["stop_reason"],
        "stop_reasons": [s["stop_reason"] for s in stages],
        "wall_time_s": time.perf_counter() - t_start,
        "loss": stages[-1]["loss"],
        "loss_terms": stages[-1]["loss_terms"],
        "initial_loss": stages[0]["initial_loss"],
        **{k: stages[-1][k] for k in ("iou", "ejected_mass_fraction", "mass_outside_target", "chamfer",
                                      "ejected_density", "detached_mass_fraction", "detached_density",
                                      "edge_width_cells")
           if k in stages[-1]},
        "n_particles": particles.n,
        "dt": stages[-1]["dt"],
        "threads": torch.get_num_threads(),
    }
    failures = [s["failed"] for s in stages if s.get("failed")]
    if failures:
        metrics["failed"] = failures[0]
        metrics["converged"] = False
    write_json(os.path.join(out_dir, "metrics.json"), metrics)
    save_state(os.path.join(out_dir, "final.npz"), particles, particles.initial_state())
    pictures.write_animation(os.path.join(out_dir, "animation.gif"), all_frames, fps=cfg.logging.fps,
                             mp4=cfg.logging.mp4)
    if grid.dim == 3 and cfg.logging.video:
        # A 3D shape is seen best turning: the final state as lit points from all around.
        from ..pictures.animation import write_gif

        write_gif(os.path.join(out_dir, "final_turntable.gif"), result["pictures"].turntable(particles.x,
                                                                                             particles.mass), fps=8)
    tb.hparams(_hparams(cfg), {k: v for k, v in metrics.items() if isinstance(v, (int, float))})
    tb.close()
    if failures:
        raise RunFailedError(f"{failures[0]} (outputs in {out_dir}; rerun with overwrite=true)")
    return metrics


def _to_dtype(p, dtype):
    cast = lambda t: None if t is None else t.to(dtype)  # noqa: E731
    return replace(p, x=cast(p.x), mass=cast(p.mass), vol=cast(p.vol), E=cast(p.E), nu=cast(p.nu), v=cast(p.v),
                   F=cast(p.F), C=cast(p.C))


def _hparams(cfg) -> dict:
    return {"algorithm": cfg.optim.algorithm, "mode": cfg.control.mode, "stride": cfg.control.stride,
            "dim": int(cfg.sim.get("dim", 2)), "n_cells": cfg.sim.n_cells, "steps": cfg.sim.steps,
            "order": cfg.sim.order, "dtype": cfg.sim.dtype,
            "E": cfg.material.E, "nu": cfg.material.nu, "penalty": cfg.loss.grid_mass.penalty,
            "scene": cfg.scene.body.shape, "target": cfg.target.region.shape, "chain": cfg.chain}


def _failure(solver, sim, particles, cfg, stage: int, initial_loss: float) -> str:
    """Why a stage optimized nothing, or '' if it did: every trial step non-finite, or no step ever accepted."""
    history = solver.history
    if not history or any(h.accepted for h in history):
        return ""
    rejected = sum(h.rejected_nonfinite for h in history)
    stable = sim.stable_dt(particles, cfl=float(cfg.sim.cfl))
    if rejected:
        why = (f"stage {stage}: every trial of the optimizer was non-finite ({rejected} rejected in "
               f"{len(history)} iteration(s)) and the loss never left its start ({initial_loss:.4g}): the simulation "
               f"blows up. ")
        if sim.dt > stable:
            return why + (f"sim.dt = {sim.dt:.3g} s exceeds the stable time step {stable:.3g} s (sim.cfl = "
                          f"{float(cfg.sim.cfl):.3g} x the CFL limit, mpmtorch.cfl_dt); set sim.dt=null (the CFL step) "
                          f"or sim.dt <= {stable:.3g}")
        return why + (f"sim.dt = {sim.dt:.3g} s is within the stable step {stable:.3g} s; lower the optimizer's "
                      f"step (optim.step_size / optim.lr) or the controls' reach (control.stride)")
    return (f"stage {stage}: the optimization never left its start (loss {initial_loss:.4g}; no iteration of "
            f"{len(history)} accepted a step, gradient norm {history[-1].grad_norm:.3g}); check the target, the loss "
            f"weights and optim.step_size / optim.lr")


def make_picture_context(cfg: DictConfig, grid, region, target_x, target_mass):
    """The pictures of a run: PictureContext (2D) or PictureContext3D (sim.dim=3)."""
    args = (grid, region, cfg.logging.render_px, int(cfg.sim.order), cfg.sim.backend)
    kw = dict(rest_density=float(cfg.scene.density), render_kinds=cfg.logging.render, target_x=target_x)
    if grid.dim == 3:
        return pictures3d.PictureContext3D(*args, target_mass=target_mass, **kw)
    return pictures.PictureContext(*args, **kw)


def make_body(cfg: DictConfig, grid, dtype):
    """The scene's particles; a particle file (scene.body shape=file) is checked: N > 0, finite values, positive
    masses, every particle inside the domain. A file that cannot be read is refused with the reader's message."""
    from hydra.errors import InstantiationException

    try:
        particles = build.make_particles(cfg.scene, cfg.material, grid, dtype, int(cfg.seed))
    except InstantiationException as exc:
        if isinstance(exc.__cause__, (ValueError, FileNotFoundError)):
            raise exc.__cause__ from None
        raise
    if cfg.scene.body.shape == "file":
        path = os.path.expanduser(cfg.scene.body.path)
        check_body(particles, path)
        if particles.x.shape[1] != grid.dim:
            raise ConfigError(f"config key 'scene.body.path': {path!r} holds {particles.x.shape[1]}D particles but the "
                              f"simulation is {grid.dim}D (sim.dim={grid.dim}); use a {particles.x.shape[1]}D sim "
                              f"(sim={'small3d' if particles.x.shape[1] == 3 else 'small'}) or a {grid.dim}D file")
        _check_inside(particles.x, grid, int(cfg.sim.order), "scene.body.path", f"the particles of {path!r}")
    return particles


def _check_inside(x: torch.Tensor, grid, order: int, key: str, what: str, hint: str = "") -> None:
    """Points [N, 2] must lie where the B-spline stencil fits the grid (the simulator clamps the body there as it
    moves, but a body that starts outside or a target is not the simulator's to clamp)."""
    lo_m, hi_m = margins(order)
    lo = torch.tensor([o + lo_m * grid.dx for o in grid.origin], dtype=x.dtype)
    hi = torch.tensor([o + (r - hi_m) * grid.dx for o, r in zip(grid.origin, grid.res)], dtype=x.dtype)
    outside = ~((x >= lo) & (x < hi)).all(dim=1)
    if bool(outside.any()):
        p = int(torch.nonzero(outside)[0])
        raise ConfigError(f"config key '{key}': {int(outside.sum())} of {what} ({x.shape[0]}) lie outside the "
                          f"simulation domain, e.g. ({float(x[p, 0]):.3g}, {float(x[p, 1]):.3g}); the grid transfers "
                          f"need them in [{float(lo[0]):.3g}, {float(hi[0]):.3g}) on each axis{hint}")


def _run_stage(cfg, out_dir, stage, grid, particles, dtype, tb, iter_offset, body, resumed=None) -> dict:
    target_cfg = _stage_target(cfg, stage)
    target_x, target_mass, region = build.make_target_points(target_cfg, grid, dtype, int(cfg.seed), body=body,
                                                             refine=build.target_refine(cfg.loss))
    target_x, target_mass = target_x.to(particles.x.device), target_mass.to(particles.x.device)
    if cfg.loss.grid_mass.weight > 0:
        # The target is not the simulator's to clamp: its points must lie where the grid-mass transfer fits.
        _check_inside(target_x, grid.refined(int(cfg.loss.grid_mass.target_refine)), int(cfg.sim.order),
                      "target.region" if stage == 1 or not cfg.chain_targets else f"chain_targets[{stage - 2}]",
                      "the target's points", "; move or shrink the target (center, size, split_gap)")
    if cfg.loss.position.weight > 0 and target_x.shape != particles.x.shape:
        raise ConfigError(f"config key 'loss.position': a position loss needs a one-to-one target, but target "
                          f"{target_cfg.region.shape!r} has {target_x.shape[0]} points for {particles.n} particles; "
                          f"set target.kind=body (e.g. target=scaled_body)")
    sim = build.make_simulator(cfg.sim, cfg.material, grid, particles)
    steps = int(cfg.sim.steps)
    controls = build.make_control_set(cfg, steps, particles)
    loss = build.make_loss(cfg.loss, grid, particles, target_x, target_mass, int(cfg.sim.order), cfg.sim.backend,
                           float(cfg.scene.density), controls=controls,
                           target_color=build.make_target_colors(target_cfg, target_x))
    solver = build.make_solver(cfg.optim)
    problem = ControlProblem(sim, particles, steps, controls, loss, checkpoint_every=int(cfg.sim.checkpoint_every))
    fp = _fingerprint(cfg, stage, particles.n)
    plain = _plain(cfg)
    ckpt_path = _checkpoint_path(out_dir, stage)
    # The run's initial loss: of the neutral controls, before a checkpoint's are loaded (and stored in each
    # checkpoint, so a resumed run reports the run's, not the loss at the moment of resuming).
    with torch.no_grad():
        initial_total, initial_terms, _ = problem.evaluate()
    initial_loss = float(initial_total)
    initial_terms = {k: float(v) for k, v in initial_terms.items()}
    done = False
    if resumed is not None:
        load_controls_into(problem.controls, resumed, ckpt_path)
        try:
            solver.load_state_dict(resumed["solver"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"checkpoint {ckpt_path}: its solver state does not fit optim={cfg.optim.algorithm} "
                                  f"({type(exc).__name__}: {exc}); pass overwrite=true to start over") from None
        extra = resumed["extra"]
        done = bool(extra.get("done", False))
        initial_loss = float(extra.get("initial_loss", initial_loss))
        initial_terms = dict(extra.get("initial_loss_terms", initial_terms))

    def extra(done_now: bool) -> dict:
        return {"done": done_now, "initial_loss": initial_loss, "initial_loss_terms": initial_terms}

    pictures_ctx = make_picture_context(cfg, grid, region, target_x, target_mass)
    gm = loss.term("grid_mass")
    progress = None
    if cfg.logging.progress and not done:
        from tqdm import tqdm

        progress = tqdm(total=solver.max_iterations, initial=solver.iteration, desc=f"morph stage {stage}",
                        unit="it", dynamic_ncols=True)

    def on_iteration(rec):
        step = iter_offset + rec.iteration
        values = {f"loss/{k}": v for k, v in rec.terms.items()}
        values.update({"loss/total": rec.loss, "optim/grad_norm": rec.grad_norm, "optim/step_size": rec.step_size,
                       "optim/line_search_trials": rec.line_search_trials, "optim/rejected_nonfinite":
                       rec.rejected_nonfinite, "time/iteration_s": rec.wall_time})
        if gm is not None or cfg.logging.image_every and rec.iteration % cfg.logging.image_every == 0:
            final = problem.final_state()
            if gm is not None:
                values["shape/mass_outside_target"] = gm.mass_outside_target(final)
            if rec.iteration % cfg.logging.image_every == 0:
                tb.image("frames/final_vs_target", step,
                         pictures_ctx.final_vs_target(final.x, particles.mass, final.F))
        tb.scalars(step, values)
        if loss.tracks_iterations:
            loss.on_iteration(rec.iteration, problem.final_state())  # e.g. OT re-matching every k iterations
        save_checkpoint(ckpt_path, fp, problem.controls, solver.state_dict(), extra(False), config=plain)
        if progress is not None:
            progress.update(1)
            progress.set_postfix(loss=f"{rec.loss:.4g}", trials=rec.line_search_trials)

    result = None
    if not done:
        result = solver.run(problem, callback=on_iteration)
        save_checkpoint(ckpt_path, fp, problem.controls, solver.state_dict(), extra(True), config=plain)
    if progress is not None:
        progress.close()
    # The animation of the returned controls (the best iterate: solvers never accept an increase for Algorithm 1;
    # for joint optimizers the last iterate is returned and recorded).
    recorder = pictures.FrameRecorder(int(cfg.logging.frames_every), steps, particles.initial_state())
    with torch.no_grad():
        r = sim.rollout(particles, steps, problem.controls, on_step=recorder)
        total, terms = loss(r.final)
    frames = [pictures_ctx.frame(x, particles.mass, F) for x, F in recorder.frames]
    tb.video("animation/best", iter_offset + solver.iteration, pictures.stack_frames(frames), cfg.logging.fps)
    tb.image("frames/final_vs_target", iter_offset + solver.iteration,
             pictures_ctx.final_vs_target(r.final.x, particles.mass, r.final.F))
    save_controls(os.path.join(out_dir, "controls.pt" if stage == int(cfg.chain) else f"controls_stage{stage}.pt"),
                  problem.controls)
    if stage < int(cfg.chain):
        save_state(os.path.join(out_dir, f"final_stage{stage}.npz"), particles, r.final)
    shape_metrics = pictures_ctx.shape_metrics(r.final.x, particles.mass, target_x)
    if particles.color is not None:  # particles that carry paint (report §6.5): the painting before and after
        pictures.write_color_pictures(out_dir, stage, pictures_ctx, particles, r.final.x)
    metrics = {
        "stage": stage,
        "iterations": solver.iteration,
        "converged": bool(solver.converged),
        # Which rule ended the stage: converged | early_stop | max_iterations | nonfinite (solvers.STOP_REASONS).
        "stop_reason": getattr(solver, "stop_reason", "") or ("converged" if solver.converged else "max_iterations"),
        "loss": float(total),
        "loss_terms": {k: float(v) for k, v in terms.items()},
        "initial_loss": initial_loss,
        "initial_loss_terms": initial_terms,
        "history": [h.loss for h in solver.history],
        "stopped_nonfinite": bool(result.stopped_nonfinite) if result is not None else False,
        "rejected_nonfinite": sum(h.rejected_nonfinite for h in solver.history),
        "dt": sim.dt,
        **shape_metrics,
    }
    failed = _failure(solver, sim, particles, cfg, stage, initial_loss)
    if failed:
        metrics["failed"], metrics["converged"] = failed, False
    if gm is not None:
        metrics["mass_outside_target"] = gm.mass_outside_target(r.final)
    write_json(os.path.join(out_dir, f"metrics_stage{stage}.json"), metrics)
    return {"metrics": metrics, "frames": frames, "final_state": r.final.detach(), "pictures": pictures_ctx}


def main() -> None:
    hydra_main("mpmtorch-morph", "morph", run_morph,
               lambda m, out: f"loss {m['initial_loss']:.4g} -> {m['loss']:.4g} in {m['iterations']} iterations "
                              f"({m['wall_time_s']:.1f} s); outputs in {out}")


if __name__ == "__main__":
    main()
