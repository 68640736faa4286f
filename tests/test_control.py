"""The control layer from Python: losses, Algorithm 1, joint optimizers, non-finite handling, checkpoints."""

import math

import pytest
import torch

from mpmtorch import ControlSchedule, FixedCorotated, Grid, Particles, Simulator
from mpmtorch.control.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from mpmtorch.control.losses import CompositeLoss, GridMassLoss, PositionLoss, WeightedTerm
from mpmtorch.control.solvers import Algorithm1, ControlProblem, JointOptimizer
from mpmtorch.shapes.primitives import disk, ring, sample_particles, sample_points


def disk_to_ring(steps=60, stride=10, mode="add", n_cells=32):
    grid = Grid.square(n_cells)
    body = sample_particles(disk((0.5, 0.5), 0.4), grid.dx, ppc=4, E=100.0, nu=0.3)
    target = sample_points(ring((0.5, 0.5), 0.5, inner_ratio=0.5), grid.dx, ppc=4)
    tmass = torch.full((target.shape[0],), grid.dx**2 / 4, dtype=torch.float64)
    sim = Simulator(grid, [FixedCorotated()], dt=0.9 * Simulator(grid, dt=1.0).stable_dt(body), dt_policy="ignore")
    loss = CompositeLoss([WeightedTerm(GridMassLoss(target, tmass, grid, body.mass), 1.0)])
    controls = ControlSchedule.every(stride, steps, body.n, mode, requires_grad=False)
    return ControlProblem(sim, body, steps, controls, loss)


def initial_loss(problem):
    with torch.no_grad():
        return float(problem.evaluate()[0])


@pytest.mark.parametrize("solver", [
    Algorithm1(step_size=0.5, max_iterations=6),
    JointOptimizer("adam", lr=0.05, max_iterations=15),
], ids=["algorithm1", "adam"])
def test_solvers_halve_the_mass_loss_disk_to_ring(solver):
    problem = disk_to_ring()
    l0 = initial_loss(problem)
    result = solver.run(problem)
    assert result.iterations <= 15
    assert result.loss < 0.5 * l0, (l0, result.loss)
    assert all(math.isfinite(float(U.abs().max())) for U in problem.controls.parameters())


def test_lbfgs_reduces_the_mass_loss():
    problem = disk_to_ring()
    l0 = initial_loss(problem)
    result = JointOptimizer("lbfgs", lr=0.5, max_iterations=6).run(problem)
    assert result.loss < 0.5 * l0


def test_line_search_never_accepts_an_increase():
    problem = disk_to_ring(steps=40)
    # A huge first step forces backtracking; every accepted iterate must still lower the loss.
    solver = Algorithm1(step_size=50.0, max_iterations=3, max_trials=12)
    l0 = initial_loss(problem)
    result = solver.run(problem)
    losses = [l0] + [h.loss for h in result.history]
    assert all(b <= a for a, b in zip(losses, losses[1:])), losses
    assert any(h.line_search_trials > len(problem.controls) for h in result.history)


def _reachable_target_problem(steps=20):
    grid = Grid.square(16)
    body = sample_particles(disk((0.5, 0.5), 0.4), grid.dx, ppc=4, E=50.0, nu=0.3)
    sim = Simulator(grid, [FixedCorotated()], dt=0.9 * Simulator(grid, dt=1.0).stable_dt(body), dt_policy="ignore")
    g = torch.Generator().manual_seed(0)
    true_U = {0: 0.05 * torch.randn(body.n, 2, 2, generator=g, dtype=torch.float64)}
    with torch.no_grad():
        target = sim.rollout(body, steps, ControlSchedule(true_U, "add")).final.x
    controls = ControlSchedule.every(steps, steps, body.n, "add", requires_grad=False)
    return ControlProblem(sim, body, steps, controls, CompositeLoss([WeightedTerm(PositionLoss(target), 1.0)]))


def test_relative_decrease_is_an_early_stop_not_convergence():
    result = Algorithm1(step_size=0.05, max_iterations=60, early_stop_rel_tol=1e-2).run(_reachable_target_problem())
    assert result.stop_reason == "early_stop" and not result.converged and result.iterations < 60
    assert result.history[-1].accepted and result.history[-1].extra["rel_decrease"] < 1e-2


def test_report_convergence_runs_past_the_relative_rule_until_an_iteration_finds_no_decrease():
    """Report §5.3: running to convergence ends only when a whole temporal iteration finds no sufficient decrease.
    The relative-decrease rule would stop this run early; the report's rule goes on, lowers the loss further, and
    stops at the first iteration whose line search fails at every control step."""
    kw = dict(step_size=0.05, max_trials=2, max_iterations=200)
    early = Algorithm1(early_stop_rel_tol=1e-2, **kw).run(_reachable_target_problem())
    solver = Algorithm1(**kw)
    full = solver.run(_reachable_target_problem())
    assert early.stop_reason == "early_stop"
    assert full.stop_reason == "converged" and full.converged and solver.stop_reason == "converged"
    assert early.iterations < full.iterations < 200
    assert full.loss < early.loss
    assert not full.history[-1].accepted and all(h.accepted for h in full.history[:-1])
    assert solver.state_dict()["stop_reason"] == "converged"


def test_iteration_cap_and_old_tol_name_are_recorded():
    result = Algorithm1(step_size=0.05, max_iterations=2).run(_reachable_target_problem())
    assert result.stop_reason == "max_iterations" and not result.converged
    assert Algorithm1(tol=1e-3).early_stop_rel_tol == 1e-3
    with pytest.raises(ValueError, match="early_stop_rel_tol"):
        Algorithm1(tol=1e-3, early_stop_rel_tol=1e-2)
    with pytest.raises(ValueError, match="early_stop_rel_tol"):
        Algorithm1(early_stop_rel_tol=-1.0)


def test_nonfinite_iterations_are_rejected_and_controls_stay_finite():
    problem = disk_to_ring(steps=30)
    solver = JointOptimizer("adam", lr=200.0, max_iterations=6)
    result = solver.run(problem)
    assert sum(h.rejected_nonfinite for h in result.history) > 0
    assert all(bool(torch.isfinite(U).all()) for U in problem.controls.parameters())
    assert math.isfinite(result.loss)


def test_nonfinite_stop_policy_ends_cleanly():
    problem = disk_to_ring(steps=30)
    result = JointOptimizer("adam", lr=200.0, max_iterations=6, on_nonfinite="stop").run(problem)
    assert result.stopped_nonfinite
    assert all(bool(torch.isfinite(U).all()) for U in problem.controls.parameters())


def test_penalty_grid_weights_empty_target_nodes():
    grid = Grid.square(16)
    body = sample_particles(disk((0.5, 0.5), 0.4), grid.dx, ppc=4)
    target = sample_points(ring((0.5, 0.5), 0.5), grid.dx, ppc=4)
    tm = torch.full((target.shape[0],), grid.dx**2 / 4, dtype=torch.float64)
    plain = GridMassLoss(target, tm, grid, body.mass, penalty=1.0, normalize=False)
    pen = GridMassLoss(target, tm, grid, body.mass, penalty=10.0, normalize=False)
    state = body.initial_state()
    diff = plain.grid_mass(state.x) - plain.target
    empty = plain.target_empty
    expect = 0.5 * (diff[~empty] ** 2).sum() + 0.5 * 10.0 * (diff[empty] ** 2).sum()
    assert torch.allclose(pen(state), expect, rtol=1e-12)
    assert float(pen(state)) > float(plain(state))


def test_finer_target_grid():
    grid = Grid.square(16)
    fine = grid.refined(2)
    assert fine.res == (33, 33) and fine.dx == pytest.approx(grid.dx / 2)
    body = sample_particles(disk((0.5, 0.5), 0.4), grid.dx, ppc=4)
    loss = GridMassLoss(body.x, body.mass, fine, body.mass)
    assert float(loss(body.initial_state())) == pytest.approx(0.0, abs=1e-20)


def test_checkpoint_refuses_corrupt_and_mismatched_files(tmp_path):
    p = tmp_path / "ck.pt"
    fp = {"config": "abc", "n_particles": 3}
    save_checkpoint(str(p), fp, {0: torch.zeros(3, 2, 2)}, {"iteration": 1})
    assert load_checkpoint(str(p), fp)["solver"]["iteration"] == 1
    with pytest.raises(CheckpointError, match="different problem"):
        load_checkpoint(str(p), {"config": "xyz", "n_particles": 3})
    p.write_bytes(p.read_bytes()[:50])
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_checkpoint(str(p), fp)
    q = tmp_path / "nan.pt"
    save_checkpoint(str(q), fp, {0: torch.full((3, 2, 2), float("nan"))}, {})
    with pytest.raises(CheckpointError, match="non-finite"):
        load_checkpoint(str(q), fp)
