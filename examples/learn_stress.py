"""Learn a constitutive model from trajectories, with the simulator as a layer of an ordinary torch training loop.

The "experiment": mpmtorch simulates an elastic disk of a known material (neo-Hookean, E = 1e3, nu = 0.3) from a few
initial velocity fields (stretches, shears, a swirl) and records the particle positions along each trajectory. The
user's model: a small MLP of the invariants of F that outputs an isotropic Kirchhoff stress,

    tau(F) = scale * (a(i) (b - I) + c(i) I),   b = F F^T,  i = ((tr b - 2) / s, (J - 1) / s),  [a, c] = MLP(i),

plugged into the simulator as a ``TorchStress`` material (its parameters are ``sim.parameters()``) and trained with
torch.optim.Adam on the position MSE over the trajectories. It never sees a stress: only positions.

Held out: (1) the stress on F samples near the deformations the trajectories visit (relative error against the
neo-Hookean tau), (2) the trajectory of an initial condition not trained on (RMS position error relative to the RMS
displacement). ``python examples/learn_stress.py`` prints both (README.md there gives the numbers); ``--fast`` is the
few-second version the tests run.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Optional, Sequence

import torch
from torch import nn

from mpmtorch import Grid, NeoHookean, Particles, Simulator, TorchStress

E_TRUE, NU_TRUE = 1e3, 0.3
f64 = torch.float64


class InvariantStress(nn.Module):
    """tau = mu0 (b - I) + lam0 (J - 1) I + scale * (a (b - I) + c I), [a, c] = MLP((tr b - 2) / s, (J - 1) / s).

    Isotropic by construction (any isotropic tau of b in 2D has the form alpha (b - I) + beta I). The first two terms
    are a rough prior (a linear material of Young's modulus ``E_guess``, half the true one: the scale of the
    stiffness, which keeps the first rollouts stable at the data's dt); the MLP, zero at the start, learns the rest."""

    def __init__(self, hidden: int = 16, E_guess: float = 0.5 * E_TRUE, nu_guess: float = NU_TRUE,
                 scale: float = 1e2, strain_scale: float = 0.1):
        super().__init__()
        self.mu0 = E_guess / (2 * (1 + nu_guess))
        self.lam0 = E_guess * nu_guess / ((1 + nu_guess) * (1 - 2 * nu_guess))
        self.scale, self.strain_scale = float(scale), float(strain_scale)
        self.net = nn.Sequential(nn.Linear(2, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                                 nn.Linear(hidden, 2))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, F: torch.Tensor, mu: torch.Tensor = None, lam: torch.Tensor = None) -> torch.Tensor:
        b = F @ F.transpose(1, 2)  # [n, 2, 2]
        J = F[:, 0, 0] * F[:, 1, 1] - F[:, 0, 1] * F[:, 1, 0]
        inv = torch.stack([b.diagonal(dim1=1, dim2=2).sum(-1) - 2.0, J - 1.0], -1) / self.strain_scale
        a, c = (self.scale * self.net(inv)).unbind(-1)
        eye = torch.eye(2, dtype=F.dtype, device=F.device)
        return (self.mu0 + a)[:, None, None] * (b - eye) + (self.lam0 * (J - 1.0) + c)[:, None, None] * eye


def neo_hookean_tau(F: torch.Tensor, E: float = E_TRUE, nu: float = NU_TRUE) -> torch.Tensor:
    """The known material's Kirchhoff stress: mu (F F^T - I) + lam log(J) I."""
    mu, lam = E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))
    J = F[:, 0, 0] * F[:, 1, 1] - F[:, 0, 1] * F[:, 1, 0]
    eye = torch.eye(2, dtype=F.dtype, device=F.device)
    return mu * (F @ F.transpose(1, 2) - eye) + lam * torch.log(J)[:, None, None] * eye


def disk(grid: Grid, radius: float = 0.2, center=(0.5, 0.5), ppc: int = 4) -> torch.Tensor:
    h = grid.dx / math.sqrt(ppc)
    ticks = torch.arange(h / 2, 1.0, h, dtype=f64)
    gx, gy = torch.meshgrid(ticks, ticks, indexing="ij")
    pts = torch.stack([gx.reshape(-1), gy.reshape(-1)], 1)
    return pts[(pts - torch.tensor(center, dtype=f64)).norm(dim=1) < radius].contiguous()


def initial_velocity(x: torch.Tensor, L: Sequence[Sequence[float]], center=(0.5, 0.5)) -> torch.Tensor:
    """A linear velocity field v = L (x - center) [N, 2] (L in 1/s: stretch, shear or swirl)."""
    return (x - torch.tensor(center, dtype=f64)) @ torch.tensor(L, dtype=f64).T


# Training initial conditions and the held-out one (velocity gradients, 1/s).
TRAIN_L = [[[10.0, 0.0], [0.0, -10.0]], [[0.0, 10.0], [10.0, 0.0]], [[8.0, 0.0], [0.0, 8.0]],
           [[-8.0, 5.0], [3.0, -8.0]]]
HELD_OUT_L = [[5.0, 7.5], [-2.5, -9.0]]


def scene(n_cells: int, steps: int, every: int):
    grid = Grid.square(n_cells)
    x = disk(grid)
    p = Particles.uniform(x, density=1.0, vol_per_particle=grid.dx ** 2 / 4, E=E_TRUE, nu=NU_TRUE)
    dt = Simulator(grid, [NeoHookean()]).stable_dt(p, cfl=0.4)
    keep = list(range(every, steps + 1, every))
    return grid, p, dt, keep


def trajectory(sim: Simulator, p: Particles, L, steps: int, keep: Sequence[int]) -> torch.Tensor:
    """Positions [len(keep), N, 2] at the kept steps of a rollout from velocity field L."""
    q = Particles(x=p.x, mass=p.mass, vol=p.vol, E=p.E, nu=p.nu, material=p.material, v=initial_velocity(p.x, L))
    out = sim.rollout(q, steps, keep=keep)
    return torch.stack([out.states[k].x for k in keep])


def stress_error(model: nn.Module, F: torch.Tensor) -> float:
    """Relative L2 error ||tau_model(F) - tau_true(F)|| / ||tau_true(F)|| over the F samples [n, 2, 2]."""
    with torch.no_grad():
        true, got = neo_hookean_tau(F), model(F)
    return float((got - true).norm() / true.norm())


def visited_F(sim: Simulator, p: Particles, L, steps: int, every: int) -> torch.Tensor:
    """The deformation gradients [n, 2, 2] of every particle at every ``every``-th step of a trajectory."""
    q = Particles(x=p.x, mass=p.mass, vol=p.vol, E=p.E, nu=p.nu, material=p.material, v=initial_velocity(p.x, L))
    out = sim.rollout(q, steps, keep=range(every, steps + 1, every))
    return torch.cat([s.F for s in out.states.values()])


def run(n_cells: int = 16, steps: int = 80, every: int = 4, iterations: int = 150, lr: float = 5e-3,
        hidden: int = 16, n_train: Optional[int] = None, seed: int = 0, log_every: int = 10, quiet: bool = False):
    torch.manual_seed(seed)
    grid, p, dt, keep = scene(n_cells, steps, every)
    train_L = TRAIN_L[:n_train] if n_train else TRAIN_L
    truth_sim = Simulator(grid, [NeoHookean()], dt=dt)
    with torch.no_grad():
        data = [trajectory(truth_sim, p, L, steps, keep) for L in train_L]
        held_out = trajectory(truth_sim, p, HELD_OUT_L, steps, keep)
        # Held-out F samples: the deformations of the held-out trajectory (never trained on).
        F_held_out = visited_F(truth_sim, p, HELD_OUT_L, steps, 2)
        strain = float((F_held_out - torch.eye(2, dtype=f64)).norm(dim=(1, 2)).square().mean().sqrt())

    model = InvariantStress(hidden)
    sim = Simulator(grid, [TorchStress(model)], dt=dt).to(f64)  # the model's parameters are sim.parameters()
    opt = torch.optim.Adam(sim.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=iterations)
    disp = torch.cat([(d - p.x).square().sum(-1).mean().reshape(1) for d in data]).mean().sqrt()

    def trajectory_error(target: torch.Tensor, L) -> float:
        with torch.no_grad():
            got = trajectory(sim, p, L, steps, keep)
        return float((got - target).square().sum(-1).mean().sqrt() / (target - p.x).square().sum(-1).mean().sqrt())

    before = {"stress_error": stress_error(model, F_held_out), "held_out_trajectory_error": trajectory_error(held_out,
                                                                                                  HELD_OUT_L)}
    t0, history = time.perf_counter(), []
    for it in range(iterations):
        opt.zero_grad()
        loss = sum((trajectory(sim, p, L, steps, keep) - d).square().sum(-1).mean() for L, d in zip(train_L, data))
        loss = loss / (len(data) * disp ** 2)  # position MSE over the trajectories / mean squared displacement
        loss.backward()
        opt.step()
        schedule.step()
        history.append(float(loss.detach()))
        if not quiet and (it % log_every == 0 or it == iterations - 1):
            print(f"iter {it:4d}  loss {float(loss.detach()):.3e}  stress error {stress_error(model, F_held_out):.3f}")
    result = {
        "n_particles": p.n, "grid": n_cells, "steps": steps, "dt": dt, "train_trajectories": len(data),
        "iterations": iterations, "train_s": time.perf_counter() - t0, "visited_strain_rms": strain,
        "loss_first": history[0], "loss_last": history[-1],
        "stress_error_before": before["stress_error"], "stress_error": stress_error(model, F_held_out),
        "held_out_trajectory_error_before": before["held_out_trajectory_error"],
        "held_out_trajectory_error": trajectory_error(held_out, HELD_OUT_L),
    }
    return result, model, sim


def main(argv: Optional[Sequence[str]] = None) -> dict:
    ap = argparse.ArgumentParser(description="Learn an MLP stress from mpmtorch trajectories of a neo-Hookean disk.")
    ap.add_argument("--fast", action="store_true", help="a short run (2 trajectories of 48 steps, 25 iterations)")
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", action="store_true", help="print the result as one JSON object")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    kw = dict(steps=48, iterations=25, lr=1.5e-2, n_train=2) if args.fast else {}
    if args.iterations is not None:
        kw["iterations"] = args.iterations
    result, _, _ = run(quiet=args.json, **kw)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"stress error on held-out F samples: {result['stress_error_before']:.3f} -> "
              f"{result['stress_error']:.3f}; held-out trajectory error: "
              f"{result['held_out_trajectory_error_before']:.3f} -> {result['held_out_trajectory_error']:.3f} "
              f"({result['iterations']} iterations, {result['train_s']:.1f} s)")
    return result


if __name__ == "__main__":
    main()
