"""``mpmtorch-morph``: optimize deformation-gradient controls so a body morphs into a target (Hydra app).

    mpmtorch-morph                                   # disk -> ring on a 32-cell grid, Algorithm 1
    mpmtorch-morph experiment=disk_to_ring optim=adam
    mpmtorch-morph ... resume=true                   # continue a killed run from its last checkpoint
    mpmtorch-morph chain=3                           # extend the animation (report §5.4) three times
    mpmtorch-morph -m optim=algorithm1,adam,lbfgs    # a local sweep (hydra/launcher=joblib for parallel jobs)

Everything lands in the run directory (``outputs/<run_name>`` by default): the resolved config, metrics.json,
controls per stage, initial and final point clouds, animation frames (GIF), and a ``tensorboard`` log directory.
"""

from __future__ import annotations

import os
import time
from dataclasses import replace

import torch
from omegaconf import DictConfig, OmegaConf

from ..control.checkpoint import config_fingerprint, load_checkpoint, load_controls_into, save_checkpoint
from ..control.solvers import ControlProblem
from ..shapes.pointcloud_io import load_particles
from . import build
from . import pictures
from .config import ConfigError, check_resumable, validate
from .entry import hydra_main
from .outputs import guard_run_dir, save_controls, save_state, write_json
from .tensorboard import TensorBoardLogger

# Keys that do not change the optimization: a checkpoint written under other values of these is still resumable.
NON_PROBLEM_KEYS = ("resume", "overwrite", "logging", "output_root", "run_name")


def _fingerprint(cfg: DictConfig, stage: int, n: int) -> dict:
    plain = OmegaConf.to_container(cfg, resolve=True)
    for k in NON_PROBLEM_KEYS:
        plain.pop(k, None)
    return {"config": config_fingerprint(plain), "stage": stage, "n_particles": n, "steps": int(cfg.sim.steps),
            "mode": cfg.control.mode, "stride": int(cfg.control.stride)}


def _stage_target(cfg: DictConfig, stage: int):
    """The target of chained stage ``stage``: ``chain_targets[stage - 2]`` merged over ``target.region``, if given."""
    if stage >= 2 and len(cfg.chain_targets) >= stage - 1:
        target = OmegaConf.to_container(cfg.target, resolve=True)
        target["region"] = OmegaConf.to_container(OmegaConf.merge(target["region"], cfg.chain_targets[stage - 2]))
        return OmegaConf.create(target)
    return cfg.target


def run_morph(cfg: DictConfig, out_dir: str) -> dict:
    """Run a (possibly chained) morph optimization described by ``cfg``, writing into ``out_dir``. Returns metrics."""
    validate(cfg)
    os.makedirs(out_dir, exist_ok=True)
    guard_run_dir(out_dir, cfg.resume, cfg.overwrite)
    if cfg.resume:
        check_resumable(out_dir)
    if cfg.sim.threads:
        torch.set_num_threads(int(cfg.sim.threads))
    torch.manual_seed(int(cfg.seed))
    dtype = build.DTYPES[cfg.sim.dtype]
    with open(os.path.join(out_dir, "config_resolved.yaml"), "w") as f:
        f.write(OmegaConf.to_yaml(cfg, resolve=True))
    grid = build.make_grid(cfg.sim)
    if cfg.init_from:
        src = os.path.join(os.path.expanduser(cfg.init_from), "final.npz")
        if not os.path.exists(src):
            raise FileNotFoundError(f"init_from={cfg.init_from}: no final.npz there; point it at a finished morph run")
        particles = _to_dtype(load_particles(src).particles, dtype)
    else:
        particles = build.make_particles(cfg.scene, cfg.material, grid, dtype, int(cfg.seed))
    save_state(os.path.join(out_dir, "initial.npz"), particles, particles.initial_state())
    tb = TensorBoardLogger(out_dir, enabled=cfg.logging.tensorboard)
    tb.text("config", OmegaConf.to_yaml(cfg, resolve=True))
    t_start = time.perf_counter()
    stages, global_iter, all_frames = [], 0, []
    body = particles  # target.kind=body maps the body as it starts stage 1, in every stage
    for stage in range(1, int(cfg.chain) + 1):
        result = _run_stage(cfg, out_dir, stage, grid, particles, dtype, tb, global_iter, body)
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
                                      "ejected_density", "edge_width_cells")
           if k in stages[-1]},
        "n_particles": particles.n,
        "dt": stages[-1]["dt"],
        "threads": torch.get_num_threads(),
    }
    write_json(os.path.join(out_dir, "metrics.json"), metrics)
    save_state(os.path.join(out_dir, "final.npz"), particles, particles.initial_state())
    pictures.write_animation(os.path.join(out_dir, "animation.gif"), all_frames, fps=cfg.logging.fps,
                             mp4=cfg.logging.mp4)
    tb.hparams(_hparams(cfg), {k: v for k, v in metrics.items() if isinstance(v, (int, float))})
    tb.close()
    return metrics


def _to_dtype(p, dtype):
    cast = lambda t: None if t is None else t.to(dtype)  # noqa: E731
    return replace(p, x=cast(p.x), mass=cast(p.mass), vol=cast(p.vol), E=cast(p.E), nu=cast(p.nu), v=cast(p.v),
                   F=cast(p.F), C=cast(p.C))


def _hparams(cfg) -> dict:
    return {"algorithm": cfg.optim.algorithm, "mode": cfg.control.mode, "stride": cfg.control.stride,
            "n_cells": cfg.sim.n_cells, "steps": cfg.sim.steps, "order": cfg.sim.order, "dtype": cfg.sim.dtype,
            "E": cfg.material.E, "nu": cfg.material.nu, "penalty": cfg.loss.grid_mass.penalty,
            "scene": cfg.scene.body.shape, "target": cfg.target.region.shape, "chain": cfg.chain}


def _run_stage(cfg, out_dir, stage, grid, particles, dtype, tb, iter_offset, body) -> dict:
    target_cfg = _stage_target(cfg, stage)
    target_x, target_mass, region = build.make_target_points(target_cfg, grid, dtype, int(cfg.seed), body=body)
    if cfg.loss.position.weight > 0 and target_x.shape != particles.x.shape:
        raise ConfigError(f"config key 'loss.position': a position loss needs a one-to-one target, but target "
                          f"{target_cfg.region.shape!r} has {target_x.shape[0]} points for {particles.n} particles; "
                          f"set target.kind=body (e.g. target=scaled_body)")
    sim = build.make_simulator(cfg.sim, cfg.material, grid, particles)
    loss = build.make_loss(cfg.loss, grid, particles, target_x, target_mass, int(cfg.sim.order), cfg.sim.backend,
                           float(cfg.scene.density))
    steps = int(cfg.sim.steps)
    controls = build.make_controls(cfg.control, steps, particles)
    solver = build.make_solver(cfg.optim)
    problem = ControlProblem(sim, particles, steps, controls, loss, checkpoint_every=int(cfg.sim.checkpoint_every))
    fp = _fingerprint(cfg, stage, particles.n)
    ckpt_path = os.path.join(out_dir, f"checkpoint_stage{stage}.pt")
    done = False
    if cfg.resume and os.path.exists(ckpt_path):
        data = load_checkpoint(ckpt_path, fp)
        load_controls_into(problem.controls, data, ckpt_path)
        solver.load_state_dict(data["solver"])
        done = bool(data["extra"].get("done", False))
    pictures_ctx = pictures.PictureContext(grid, region, cfg.logging.render_px, int(cfg.sim.order), cfg.sim.backend,
                                           rest_density=float(cfg.scene.density), render_kinds=cfg.logging.render,
                                           target_x=target_x)
    with torch.no_grad():
        initial_total, initial_terms, _ = problem.evaluate()
    initial_loss = float(initial_total)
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
        save_checkpoint(ckpt_path, fp, problem.controls, solver.state_dict(), {"done": False})
        if progress is not None:
            progress.update(1)
            progress.set_postfix(loss=f"{rec.loss:.4g}", trials=rec.line_search_trials)

    result = None
    if not done:
        result = solver.run(problem, callback=on_iteration)
        save_checkpoint(ckpt_path, fp, problem.controls, solver.state_dict(), {"done": True})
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
    metrics = {
        "stage": stage,
        "iterations": solver.iteration,
        "converged": bool(solver.converged),
        # Which rule ended the stage: converged | early_stop | max_iterations | nonfinite (solvers.STOP_REASONS).
        "stop_reason": getattr(solver, "stop_reason", "") or ("converged" if solver.converged else "max_iterations"),
        "loss": float(total),
        "loss_terms": {k: float(v) for k, v in terms.items()},
        "initial_loss": initial_loss,
        "initial_loss_terms": {k: float(v) for k, v in initial_terms.items()},
        "history": [h.loss for h in solver.history],
        "stopped_nonfinite": bool(result.stopped_nonfinite) if result is not None else False,
        "rejected_nonfinite": sum(h.rejected_nonfinite for h in solver.history),
        "dt": sim.dt,
        **shape_metrics,
    }
    if gm is not None:
        metrics["mass_outside_target"] = gm.mass_outside_target(r.final)
    write_json(os.path.join(out_dir, f"metrics_stage{stage}.json"), metrics)
    return {"metrics": metrics, "frames": frames, "final_state": r.final.detach()}


def main() -> None:
    hydra_main("mpmtorch-morph", "morph", run_morph,
               lambda m, out: f"loss {m['initial_loss']:.4g} -> {m['loss']:.4g} in {m['iterations']} iterations "
                              f"({m['wall_time_s']:.1f} s); outputs in {out}")


if __name__ == "__main__":
    main()
