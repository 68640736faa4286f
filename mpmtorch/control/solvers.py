"""Solvers of the spacetime control problem: the report's Algorithm 1 and joint optimization with torch optimizers.

A ``ControlProblem`` is a simulator, a body, a horizon of T steps, controls (any mpmtorch.control.Control, e.g.
per-particle F controls every ``control_stride`` steps, or several kinds together in a ``Controls``) and a loss of the
final state. Solvers see the controls only through the protocol (``steps``, ``parameters_at(step)``,
``parameters()``), change them in place and report one ``IterationRecord`` per iteration to a callback
(TensorBoard, checkpoints and progress bars hook in there).

Algorithm 1 (temporal iterations): for each control step k in temporal order, simulate from the cached state at k,
take the gradient of the loss w.r.t. the tensors of step k alone (every kind's) and do gradient descent with a
backtracking line search (halve the step until the Armijo condition L(U - a d) <= L(U) - c a <g, d> holds, at most
``max_trials`` halvings); with ``normalized=True`` the direction is d = g / |g| as in the authors' code. With
several control kinds at a step (F and mass, F and material) each control's gradient is normalized on its own,
d_c = step_scale_c g_c / |g_c| (``normalize_per_kind=True``, the default; ``Control.step_groups_at``), so one step
of length a moves every kind by a * step_scale in its own parametrization: raw gradients of different kinds differ
by orders of magnitude, and one norm over all of them (``normalize_per_kind=False``) lets the largest take the whole
step while the others barely move. With F alone both are the same computation, bit for bit. The states at all
later control steps are taken from the accepted trial rollout, so optimizing step k only simulates from k on.
(The joint optimizers need no per-kind scaling: Adam's step is already scaled per coordinate.)

Stop rules of Algorithm 1, recorded as ``stop_reason`` (see ``STOP_REASONS``):

- ``converged`` -- the report's rule (§5.3, "running to convergence"): a whole temporal iteration in which the line
  search finds a sufficient (Armijo) decrease at no control step. The next iteration would repeat this one exactly.
- ``early_stop`` -- optional and off by default: a temporal iteration that lowers the loss by less than
  ``early_stop_rel_tol`` (relative). It is *not* convergence: ``converged`` stays False.
- ``max_iterations`` -- the iteration cap was reached first.
- ``nonfinite`` -- ``on_nonfinite='stop'`` and a rollout or gradient was non-finite.

Joint: all controls at once with Adam or L-BFGS, one full rollout per evaluation.

Non-finite losses or gradients (or a rollout that raises SimulationError) never reach the controls: the iteration or
line-search trial is rejected and counted; ``on_nonfinite='stop'`` ends the run cleanly instead.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Optional

import torch

from .controls import Controls
from .losses import CompositeLoss
from ..physics.particles import Particles, State
from ..physics.simulator import Simulator
from ..physics.stability import SimulationError

NONFINITE_POLICIES = ("skip", "stop")
# Why a solver stopped; "" while it has not stopped.
STOP_REASONS = ("converged", "early_stop", "max_iterations", "nonfinite")
# After a rejected (non-finite) joint iteration the controls return to the last finite point and the learning rate
# is multiplied by this, so the run continues instead of repeating the same step.
NONFINITE_LR_SHRINK = 0.5


@dataclass
class IterationRecord:
    iteration: int
    loss: float
    terms: dict
    grad_norm: float
    step_size: float
    line_search_trials: int
    accepted: bool
    rejected_nonfinite: int
    wall_time: float
    extra: dict = field(default_factory=dict)


@dataclass
class SolveResult:
    iterations: int
    loss: float
    terms: dict
    converged: bool
    stopped_nonfinite: bool
    history: list
    stop_reason: str = ""  # one of STOP_REASONS


class ControlProblem:
    """The spacetime control problem: minimize loss(final state) over the controls of ``controls``."""

    def __init__(self, sim: Simulator, particles: Particles, steps: int, controls, loss: CompositeLoss,
                 checkpoint_every: int = 0):
        if steps < 1:
            raise ValueError(f"ControlProblem: steps must be >= 1, got {steps}")
        # One control or a list of them, held as a Controls (itself a Control).
        controls = Controls.of(controls)
        bad = [t for t in controls.steps if t >= steps]
        if bad:
            raise ValueError(f"ControlProblem: control steps {bad} are not before the horizon of {steps} steps")
        self.sim, self.particles, self.steps = sim, particles, steps
        self.controls, self.loss, self.checkpoint_every = controls, loss, checkpoint_every
        self.initial_state = sim.initial_state(particles)

    def evaluate(self, state: Optional[State] = None, start_step: int = 0, keep=()):
        """Roll out from ``state`` at ``start_step`` to the horizon: (total loss, terms, rollout)."""
        r = self.sim.rollout(self.particles, self.steps - start_step, self.controls,
                             state=self.initial_state if state is None else state, start_step=start_step,
                             checkpoint_every=self.checkpoint_every, keep=keep)
        total, terms = self.loss(r.final)
        return total, terms, r

    def final_state(self) -> State:
        with torch.no_grad():
            return self.evaluate()[2].final


def _norm(ts) -> float:
    """The 2-norm of several tensors taken as one vector (of one tensor: exactly its norm)."""
    if len(ts) == 1:
        return float(ts[0].norm())
    return math.sqrt(sum(float(t.norm()) ** 2 for t in ts))


def _finite(*ts) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in ts)


def _as_floats(terms: dict) -> dict:
    return {k: float(v.detach()) if isinstance(v, torch.Tensor) else float(v) for k, v in terms.items()}


class Algorithm1:
    """The report's Algorithm 1 with a backtracking line search."""

    def __init__(self, step_size: float = 0.1, normalized: bool = True, shrink: float = 0.5, max_trials: int = 8,
                 armijo: float = 1e-4, max_iterations: int = 10, on_nonfinite: str = "skip",
                 early_stop_rel_tol: Optional[float] = None, tol: Optional[float] = None,
                 normalize_per_kind: bool = True):
        if tol is not None:  # the name this early stop had when it was (wrongly) called convergence
            if early_stop_rel_tol is not None and early_stop_rel_tol != tol:
                raise ValueError(f"Algorithm1: tol is the old name of early_stop_rel_tol; give one, got "
                                 f"tol={tol!r} and early_stop_rel_tol={early_stop_rel_tol!r}")
            early_stop_rel_tol = tol
        if not (step_size > 0 and 0 < shrink < 1 and max_trials >= 1 and armijo >= 0 and max_iterations >= 0):
            raise ValueError("Algorithm1: need step_size > 0, 0 < shrink < 1, max_trials >= 1, armijo >= 0, "
                             "max_iterations >= 0")
        if on_nonfinite not in NONFINITE_POLICIES:
            raise ValueError(f"Algorithm1: on_nonfinite must be one of {NONFINITE_POLICIES}, got {on_nonfinite!r}")
        if early_stop_rel_tol is not None and not early_stop_rel_tol >= 0:
            raise ValueError(f"Algorithm1: early_stop_rel_tol must be None (off) or >= 0, got {early_stop_rel_tol!r}")
        self.step_size, self.normalized, self.shrink = step_size, normalized, shrink
        self.normalize_per_kind = bool(normalize_per_kind)
        self.max_trials, self.armijo, self.early_stop_rel_tol = max_trials, armijo, early_stop_rel_tol
        self.max_iterations, self.on_nonfinite = max_iterations, on_nonfinite
        self.iteration = 0
        self.converged = False
        self.stop_reason = ""
        self.history: list = []

    def state_dict(self) -> dict:
        return {"iteration": self.iteration, "converged": self.converged, "stop_reason": self.stop_reason,
                "history": [asdict(h) for h in self.history]}

    def load_state_dict(self, sd: dict) -> None:
        self.iteration, self.converged = int(sd["iteration"]), bool(sd["converged"])
        # Checkpoints from before stop reasons: a converged run stopped by the only rule there was.
        self.stop_reason = str(sd.get("stop_reason", "converged" if self.converged else ""))
        self.history = [IterationRecord(**h) for h in sd["history"]]

    def _trial_loss(self, problem: ControlProblem, state: State, k: int, later: list):
        try:
            with torch.no_grad():
                total, terms, r = problem.evaluate(state, k, keep=later)
        except SimulationError:
            return None, None, None
        if not _finite(total):
            return None, None, None
        return total, terms, r

    def _direction(self, groups: list, gs: list) -> list:
        """The descent direction for the gradients ``gs`` of the tensors of ``groups`` ([(name, scale, tensors)],
        concatenated in that order): g itself, g / |g| over all of them, or per group scale g_c / |g_c| (a group
        whose gradient is exactly 0 stays where it is)."""
        if not self.normalized:
            return list(gs)
        if not self.normalize_per_kind or len(groups) == 1 and groups[0][1] == 1.0:
            gn = _norm(gs)
            return [g / gn for g in gs]
        ds, i = [], 0
        for _, scale, ts in groups:
            own = gs[i:i + len(ts)]
            i += len(ts)
            gn = _norm(own)
            if gn == 0.0:
                ds += [torch.zeros_like(g) for g in own]
            else:
                ds += [g / gn if scale == 1.0 else g * (scale / gn) for g in own]
        return ds

    def run(self, problem: ControlProblem, callback: Optional[Callable[[IterationRecord], None]] = None) -> SolveResult:
        steps = problem.controls.steps
        stopped = False
        with torch.no_grad():
            total, terms, r = problem.evaluate(keep=steps)
        loss, cur_terms, cache = float(total), _as_floats(terms), dict(r.states)
        if self.stop_reason in ("early_stop", "nonfinite"):
            self.stop_reason = ""  # a resumed run continues past an optional stop; convergence is final
        while self.iteration < self.max_iterations and not self.stop_reason:
            t0 = time.perf_counter()
            loss_start = loss
            trials_total, rejected, grad_sq, last_alpha, accepted_any = 0, 0, 0.0, 0.0, False
            # Per control (kind): the gradient norm and the length of the accepted moves, each summed in quadrature
            # over the control steps of this iteration (what shows whether every kind moves).
            grad_sq_by, move_sq_by = {}, {}
            for j, k in enumerate(steps):
                groups = problem.controls.step_groups_at(k)
                params = [U for _, _, ts in groups for U in ts]
                if not params:
                    continue
                later = steps[j + 1:]
                state_k = cache[k].detach()
                for U in params:
                    U.requires_grad_(True)
                    U.grad = None
                try:
                    total_k, _, _ = problem.evaluate(state_k, k)
                    gs = torch.autograd.grad(total_k, params)
                except SimulationError:
                    rejected += 1
                    if self.on_nonfinite == "stop":
                        stopped = True
                        break
                    continue
                if not _finite(total_k, *gs):
                    rejected += 1
                    if self.on_nonfinite == "stop":
                        stopped = True
                        break
                    continue
                base = float(total_k.detach())
                gn = _norm(gs)
                grad_sq += gn * gn
                i = 0
                for name, _, ts in groups:
                    grad_sq_by[name] = grad_sq_by.get(name, 0.0) + _norm(gs[i:i + len(ts)]) ** 2
                    i += len(ts)
                if gn == 0.0:
                    continue
                ds = self._direction(groups, gs)
                slope = sum(float((g * d).sum()) for g, d in zip(gs, ds))
                alpha = self.step_size
                for trial in range(self.max_trials):
                    trials_total += 1
                    old = [U.detach().clone() for U in params]
                    with torch.no_grad():
                        for U, d in zip(params, ds):
                            U.sub_(alpha * d)
                    new_total, new_terms, new_r = self._trial_loss(problem, state_k, k, later)
                    if new_total is not None and float(new_total) <= base - self.armijo * alpha * slope:
                        loss, cur_terms = float(new_total), _as_floats(new_terms)
                        for s in later:
                            cache[s] = new_r.states[s]
                        last_alpha, accepted_any = alpha, True
                        i = 0
                        for name, _, ts in groups:
                            move_sq_by[name] = move_sq_by.get(name, 0.0) + (alpha * _norm(ds[i:i + len(ts)])) ** 2
                            i += len(ts)
                        break
                    if new_total is None:
                        rejected += 1
                    with torch.no_grad():
                        for U, o in zip(params, old):
                            U.copy_(o)
                    alpha *= self.shrink
                for U in params:
                    U.requires_grad_(False)
            self.iteration += 1
            rel = (loss_start - loss) / max(abs(loss_start), 1e-300)
            # The report's convergence: no accepted step at any control step, so the deterministic next iteration
            # would repeat this one.
            self.converged = (not stopped) and not accepted_any
            if stopped:
                self.stop_reason = "nonfinite"
            elif self.converged:
                self.stop_reason = "converged"
            elif self.early_stop_rel_tol is not None and rel < self.early_stop_rel_tol:
                self.stop_reason = "early_stop"
            elif self.iteration >= self.max_iterations:
                self.stop_reason = "max_iterations"
            rec = IterationRecord(self.iteration, loss, cur_terms, math.sqrt(grad_sq), last_alpha, trials_total,
                                  accepted_any, rejected, time.perf_counter() - t0,
                                  extra={"rel_decrease": rel, "stop_reason": self.stop_reason,
                                         "grad_norm_by_kind": {n: math.sqrt(v) for n, v in grad_sq_by.items()},
                                         "move_by_kind": {n: math.sqrt(move_sq_by.get(n, 0.0))
                                                          for n in grad_sq_by}})
            self.history.append(rec)
            if callback is not None:
                callback(rec)
        for U in problem.controls.parameters():
            U.requires_grad_(False)
        if not self.stop_reason and self.iteration >= self.max_iterations:
            self.stop_reason = "max_iterations"  # max_iterations=0, or a resumed run already at its cap
        return SolveResult(self.iteration, loss, cur_terms, self.converged, stopped, self.history,
                           self.stop_reason)


class JointOptimizer:
    """All controls at once with torch.optim.Adam or torch.optim.LBFGS (strong-Wolfe line search)."""

    KINDS = ("adam", "lbfgs")

    def __init__(self, kind: str = "adam", lr: float = 1e-2, max_iterations: int = 50, tol: float = 1e-4,
                 patience: int = 5, clip_grad_norm: Optional[float] = None, on_nonfinite: str = "skip",
                 lbfgs_history: int = 10, lbfgs_max_eval: int = 20):
        if kind not in self.KINDS:
            raise ValueError(f"JointOptimizer: kind must be one of {self.KINDS}, got {kind!r}")
        if not (lr > 0 and max_iterations >= 0 and patience >= 1):
            raise ValueError("JointOptimizer: need lr > 0, max_iterations >= 0, patience >= 1")
        if on_nonfinite not in NONFINITE_POLICIES:
            raise ValueError(f"JointOptimizer: on_nonfinite must be one of {NONFINITE_POLICIES}, got {on_nonfinite!r}")
        self.kind, self.lr, self.max_iterations, self.tol, self.patience = kind, lr, max_iterations, tol, patience
        self.clip_grad_norm, self.on_nonfinite = clip_grad_norm, on_nonfinite
        self.lbfgs_history, self.lbfgs_max_eval = lbfgs_history, lbfgs_max_eval
        self.iteration = 0
        self.converged = False
        self.stop_reason = ""
        self.history: list = []
        self._opt = None
        self._pending_opt_state = None
        # The best iterate seen (lowest finite loss); the run returns it, so a last noisy Adam step costs nothing.
        self.best_loss = float("inf")
        self.best: Optional[list] = None

    def _optimizer(self, params):
        if self._opt is None:
            if self.kind == "adam":
                self._opt = torch.optim.Adam(params, lr=self.lr)
            else:
                self._opt = torch.optim.LBFGS(params, lr=self.lr, max_iter=1, max_eval=self.lbfgs_max_eval,
                                              history_size=self.lbfgs_history, line_search_fn="strong_wolfe",
                                              tolerance_grad=0.0, tolerance_change=0.0)
            if self._pending_opt_state is not None:
                self._opt.load_state_dict(self._pending_opt_state)
                self._pending_opt_state = None
        return self._opt

    def state_dict(self) -> dict:
        return {"iteration": self.iteration, "converged": self.converged, "history": [asdict(h) for h in self.history],
                "optimizer": self._opt.state_dict() if self._opt is not None else self._pending_opt_state,
                "best_loss": self.best_loss, "best": self.best}

    def load_state_dict(self, sd: dict) -> None:
        self.iteration, self.converged = int(sd["iteration"]), bool(sd["converged"])
        self.history = [IterationRecord(**h) for h in sd["history"]]
        self._opt = None
        self._pending_opt_state = sd.get("optimizer")
        self.best_loss = float(sd.get("best_loss", float("inf")))
        self.best = sd.get("best")

    def run(self, problem: ControlProblem, callback: Optional[Callable[[IterationRecord], None]] = None) -> SolveResult:
        params = list(problem.controls.parameters())
        for p in params:
            p.requires_grad_(True)
        opt = self._optimizer(params)
        stopped = False
        last = {"loss": float("nan"), "terms": {}}
        last_good = [p.detach().clone() for p in params]
        while self.iteration < self.max_iterations and not self.converged and not stopped:
            t0 = time.perf_counter()
            backup = [p.detach().clone() for p in params]
            evals = {"n": 0, "bad": 0}

            def closure():
                opt.zero_grad(set_to_none=False)
                evals["n"] += 1
                try:
                    total, terms, _ = problem.evaluate()
                except SimulationError:
                    evals["bad"] += 1
                    return torch.tensor(float("inf"), dtype=params[0].dtype)
                if not _finite(total):
                    evals["bad"] += 1
                    return total.detach()
                total.backward()
                if not _finite(*[p.grad for p in params]):
                    evals["bad"] += 1
                    for p in params:
                        p.grad.zero_()
                    return torch.tensor(float("inf"), dtype=params[0].dtype)
                if self.clip_grad_norm:
                    torch.nn.utils.clip_grad_norm_(params, self.clip_grad_norm)
                last["loss"], last["terms"] = float(total.detach()), _as_floats(terms)
                if last["loss"] < self.best_loss:
                    self.best_loss = last["loss"]
                    self.best = [p.detach().clone() for p in params]
                return total.detach()

            if self.kind == "adam":
                # Adam's step is taken after a finite evaluation; a non-finite evaluation means the previous step
                # went too far, so the controls go back to the last finite point.
                loss_t = closure()
                ok = bool(torch.isfinite(loss_t))
                if ok:
                    grad_norm = float(torch.sqrt(sum((p.grad * p.grad).sum() for p in params)))
                    last_good = [p.detach().clone() for p in params]
                    opt.step()
                else:
                    backup = last_good
            else:
                loss_t = opt.step(closure)
                ok = bool(torch.isfinite(loss_t)) and _finite(*params)
                grad_norm = float(torch.sqrt(sum((p.grad * p.grad).sum() for p in params))) if ok else float("nan")
            rejected = evals["bad"]
            if not ok or not _finite(*params):
                with torch.no_grad():
                    for p, b in zip(params, backup):
                        p.copy_(b)
                for group in opt.param_groups:
                    group["lr"] *= NONFINITE_LR_SHRINK
                rejected = max(rejected, 1)
                grad_norm = float("nan")
                if self.on_nonfinite == "stop":
                    stopped = True
            self.iteration += 1
            rec = IterationRecord(self.iteration, last["loss"], dict(last["terms"]), grad_norm,
                                  float(opt.param_groups[0]["lr"]), evals["n"],
                                  ok, rejected, time.perf_counter() - t0)
            self.history.append(rec)
            window = [h.loss for h in self.history[-(self.patience + 1):] if math.isfinite(h.loss)]
            if len(window) == self.patience + 1:
                rel = (window[0] - min(window[1:])) / max(abs(window[0]), 1e-300)
                self.converged = rel < self.tol
            if callback is not None:
                callback(rec)
        for p in params:
            p.requires_grad_(False)
            p.grad = None
        # Return the better of the last iterate and the best evaluated one (Adam's last step is never evaluated
        # by the loop; a last step that made the rollout non-finite is undone).
        try:
            with torch.no_grad():
                total, terms, _ = problem.evaluate()
            good = _finite(total) and float(total) <= self.best_loss
        except SimulationError:
            good = False
        if not good:
            with torch.no_grad():
                for p, b in zip(params, self.best if self.best is not None else last_good):
                    p.copy_(b)
                total, terms, _ = problem.evaluate()
        # A joint optimizer has no temporal iteration to fail; its "converged" is the plateau rule above.
        self.stop_reason = ("nonfinite" if stopped else "converged" if self.converged else
                            "max_iterations" if self.iteration >= self.max_iterations else "")
        return SolveResult(self.iteration, float(total), _as_floats(terms), self.converged, stopped, self.history,
                           self.stop_reason)
