"""The simulator as a user meets it: the README example, what a no_grad rollout keeps (nothing), what a rollout with
gradients keeps (only the particle state of each step), optional plastic state, and clear errors for bad arguments."""

from __future__ import annotations

import gc
import math
from collections import Counter
import re
import weakref
from pathlib import Path

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

import mpmtorch
from mpmtorch.bench.meters import SavedBytes
from mpmtorch import (ControlSchedule, FixedCorotated, Fluid, Grid, NeoHookean, Particles, Simulator, Snow,
                      TorchStress, Walls)

ROOT = Path(__file__).resolve().parents[1]
GRID = Grid.square(16)
f64 = torch.float64


pytestmark = pytest.mark.usefixtures("one_thread")


def disk(n: int = 80, center=(0.5, 0.55), radius: float = 0.18, seed: int = 0, dtype=f64) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    th = 2 * math.pi * torch.rand(n, dtype=f64, generator=gen)
    r = radius * torch.rand(n, dtype=f64, generator=gen).sqrt()
    return torch.stack([center[0] + r * th.cos(), center[1] + r * th.sin()], 1).to(dtype)


# ------------------------------------------------------------------------------------------------ README


def test_readme_example_runs():
    """The 'Use it from Python' block of README.md, executed as written."""
    text = (ROOT / "README.md").read_text()
    m = re.search(r"## Use it from Python\s*```python\n(.*?)```", text, re.S)
    assert m, "README.md has no 'Use it from Python' python block"
    ns: dict = {}
    exec(compile(m.group(1), "README.md", "exec"), ns)
    assert torch.isfinite(ns["loss"]).item()
    grad = ns["body"].x.grad
    assert grad is not None and bool(torch.isfinite(grad).all()) and float(grad.abs().max()) > 0


def test_few_line_example():
    """These particles, this material, this grid, these walls, this dt, T steps, this loss, backward."""
    grid = mpmtorch.Grid.square(32)
    x = disk(200, (0.5, 0.6), 0.15).requires_grad_()
    body = mpmtorch.Particles.uniform(x, density=1.0, vol_per_particle=grid.dx ** 2 / 4, E=1e3, nu=0.3)
    sim = mpmtorch.Simulator(grid, [mpmtorch.FixedCorotated()], dt=4e-4, gravity=(0, -9.8),
                             walls=mpmtorch.Walls.all("slip", band=3))
    assert sim.dt <= sim.stable_dt(body)
    target = torch.tensor([0.5, 0.3], dtype=f64)
    final = sim.rollout(body, steps=100).final
    loss = (final.x - target).square().sum()
    loss.backward()
    assert x.grad is not None and bool(torch.isfinite(x.grad).all())


# ------------------------------------------------------------------------------------------------ memory


def scene(requires_grad: bool = True):
    x = disk().requires_grad_(requires_grad)
    p = Particles.uniform(x, 1.0, GRID.dx ** 2 / 4, 500.0, 0.3)
    E = torch.tensor(500.0, dtype=f64, requires_grad=requires_grad)
    p.E = E.expand(p.n)
    controls = ControlSchedule.every(10, 50, p.n, "multiply", requires_grad=requires_grad)
    return p, controls


@pytest.mark.parametrize("checkpoint_every", [0, 7])
def test_no_grad_rollout_keeps_nothing(checkpoint_every):
    """Under no_grad, nothing is saved for backward and no per-step state outlives its step, even when the inputs
    require grad."""
    p, controls = scene()
    sim = Simulator(GRID, dt=5e-4, gravity=(0, -9.8))
    alive = []
    with torch.no_grad(), SavedBytes() as saved:
        out = sim.rollout(p, 50, controls=controls, checkpoint_every=checkpoint_every,
                          on_step=lambda t, s: alive.append(weakref.ref(s.x)))
    assert saved.count == 0
    assert out.final.x.grad_fn is None and not out.final.x.requires_grad
    gc.collect()
    survivors = [r for r in alive[:-1] if r() is not None]
    assert not survivors, f"{len(survivors)} per-step states outlived the rollout"
    if checkpoint_every == 0:
        # The same rollout with gradients keeps every step's state alive (saved for backward): the check can fail.
        alive.clear()
        out = sim.rollout(p, 50, controls=controls, on_step=lambda t, s: alive.append(weakref.ref(s.x)))
        gc.collect()
        assert all(r() is not None for r in alive)


def test_rollout_with_grad_keeps_only_particle_state():
    """With gradients, each step saves its particle inputs (x, v, C, F: 12 numbers per particle in 2D, the stress
    being evaluated inside the substep op; 16 with the stress op's stress where the stress is not fused) and nothing
    grid-sized; mass, volume and the Lame parameters are shared by every step."""
    p, _ = scene()
    sim = Simulator(GRID, dt=5e-4, gravity=(0, -9.8))
    steps = 40
    with SavedBytes() as saved:
        out = sim.rollout(p, steps)
    per_particle_step = saved.nbytes / (p.n * steps)
    assert 12 * 8 <= per_particle_step <= 12 * 8 * 1.05, per_particle_step  # float64
    out.final.x.sum().backward()
    sim.fuse_stress = False
    with SavedBytes() as unfused:
        sim.rollout(scene()[0], steps)
    assert 16 * 8 <= unfused.nbytes / (p.n * steps) <= 16 * 8 * 1.05
    # Checkpointing every 10 steps keeps one state per segment (plus one segment while it is recomputed).
    p, _ = scene()
    with SavedBytes() as saved_ck:
        sim.rollout(p, steps, checkpoint_every=10)
    assert saved_ck.nbytes < saved.nbytes / 4


class DispatchedOps(TorchDispatchMode):
    """Names of the ops (aten and mpmtorch) dispatched while active."""

    def __init__(self):
        super().__init__()
        self.names: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.names.append(str(func))
        return func(*args, **(kwargs or {}))


def per_step_ops(sim, p, controls, grad: bool) -> tuple[Counter, int]:
    """The ops (forward and, with grad, backward) that steps 5..9 of a rollout add to a 5-step rollout, and the
    saved-for-backward bytes of 10 steps. The difference removes the per-rollout set-up ops."""
    def run(steps):
        q = Particles(**{k: getattr(p, k) for k in ("x", "mass", "vol", "E", "nu", "material")})
        q.x = p.x.detach().clone().requires_grad_(grad)
        with torch.set_grad_enabled(grad), DispatchedOps() as ops:
            with SavedBytes() as saved:
                final = sim.rollout(q, steps, controls=controls).final
            if grad:
                final.x.sum().backward()
        return Counter(ops.names), saved.nbytes
    five, _ = run(5)
    ten, nbytes = run(10)
    return ten - five, nbytes


@pytest.mark.parametrize("grad", [False, True], ids=["no_grad", "grad"])
def test_unused_features_cost_nothing(grad):
    """A Snow and a TorchStress material no particle uses, zero gravity and drag and an empty control schedule
    dispatch exactly the ops of the plain scene per step (one substep_elastic op, the stress fused into the substep,
    and with gradients its backward op; the kirchhoff_stress and substep ops with fuse_stress off) and save exactly
    the same bytes."""
    p, _ = scene(requires_grad=False)
    plain = Simulator(GRID, [FixedCorotated()], dt=5e-4)
    declared = Simulator(GRID, [FixedCorotated(), Snow(), TorchStress(lambda F, mu, lam: 0 * F)], dt=5e-4,
                         gravity=(0.0, 0.0), drag=0.0)
    # Run as one multi-step op per rollout (Simulator.batch_steps), both scenes dispatch one rollout_elastic op per
    # rollout, so nothing per step, where its steps run inside the op; with gradients the op's autograd node runs the
    # steps' substep_elastic ops (one per step) through the dispatcher, and one backward op per rollout.
    ops_plain, bytes_plain = per_step_ops(plain, p, None, grad)
    ops_declared, bytes_declared = per_step_ops(declared, p, ControlSchedule({}, "add"), grad)
    assert ops_declared == ops_plain and bytes_declared == bytes_plain
    assert +ops_plain == (Counter({"mpmtorch.substep_elastic.default": 5}) if grad else Counter())
    # Step by step, what a step dispatches:
    plain.batch_steps = declared.batch_steps = False
    ops_plain, bytes_plain = per_step_ops(plain, p, None, grad)
    ops_declared, bytes_declared = per_step_ops(declared, p, ControlSchedule({}, "add"), grad)
    assert ops_declared == ops_plain
    assert bytes_declared == bytes_plain
    assert ops_plain["mpmtorch.substep_elastic.default"] == 5
    if not grad:
        assert sum(ops_plain.values()) == 5  # one fused op per step, nothing else
    else:
        assert ops_plain["mpmtorch.substep_elastic_backward.default"] == 5
        print("ops per 5 steps with backward:", dict(ops_plain))
    # Gravity and drag are parameters of the fused substep, not extra ops.
    with_gravity = Simulator(GRID, [FixedCorotated()], dt=5e-4, gravity=(0, -9.8), drag=1.0)
    with_gravity.batch_steps = False
    ops_gravity, _ = per_step_ops(with_gravity, p, None, grad)
    assert ops_gravity == ops_plain
    plain.fuse_stress = declared.fuse_stress = False
    ops_plain, bytes_plain = per_step_ops(plain, p, None, grad)
    ops_declared, bytes_declared = per_step_ops(declared, p, ControlSchedule({}, "add"), grad)
    assert ops_declared == ops_plain and bytes_declared == bytes_plain
    assert ops_plain["mpmtorch.kirchhoff_stress.default"] == 5 and ops_plain["mpmtorch.substep.default"] == 5
    if not grad:
        assert sum(ops_plain.values()) == 10  # one stress op and one fused substep op per step, nothing else
    else:
        assert ops_plain["mpmtorch.substep_backward.default"] == 5
        assert ops_plain["mpmtorch.kirchhoff_stress_backward.default"] == 5


def test_plain_scene_has_no_plastic_state():
    p, _ = scene(requires_grad=False)
    for materials in ([FixedCorotated()], [NeoHookean()], [Fluid()], [TorchStress(lambda F, mu, lam: 0 * F)],
                      [FixedCorotated(), Snow()]):  # a Snow entry no particle uses adds nothing
        sim = Simulator(GRID, materials, dt=5e-4)
        assert sim.initial_state(p).Jp is None
        assert sim.rollout(p, 3).final.Jp is None
    p.material = (torch.arange(p.n) % 2).to(torch.int64)
    sim = Simulator(GRID, [FixedCorotated(), Snow()], dt=5e-4)
    s = sim.rollout(p, 3).final
    assert s.Jp is not None and s.Jp.shape == (p.n,)


def test_rollout_records_frames_and_keeps_states():
    p, _ = scene(requires_grad=False)
    sim = Simulator(GRID, dt=5e-4)
    out = sim.rollout(p, 25, record_every=10, keep=(0, 12, 25))
    assert out.frame_steps == [0, 10, 20, 25] and len(out.frames) == 4
    assert sorted(out.states) == [0, 12, 25]
    assert torch.equal(out.states[25].x, out.final.x)
    # Continuing from a kept state gives the same trajectory as one long rollout.
    again = sim.rollout(p, 13, state=out.states[12], start_step=12).final
    assert torch.equal(again.x, out.final.x)


# ------------------------------------------------------------------------------------------------ errors


def test_bad_arguments_raise_clear_errors():
    p, _ = scene(requires_grad=False)
    with pytest.raises(ValueError, match="backend must be one of"):
        Simulator(GRID, backend="cuda_magic")
    with pytest.raises(ValueError, match="out_of_domain must be one of"):
        Simulator(GRID, out_of_domain="wrap")
    with pytest.raises(ValueError, match="order must be 2"):
        Simulator(GRID, order=4)
    with pytest.raises(ValueError, match="dt must be positive"):
        Simulator(GRID, dt=0.0)
    with pytest.raises(ValueError, match="dt_policy"):
        Simulator(GRID, dt_policy="sometimes")
    with pytest.raises(ValueError, match="drag"):
        Simulator(GRID, drag=-1.0)
    with pytest.raises(TypeError, match="grid must be a mpmtorch.Grid"):
        Simulator((16, 16))
    with pytest.raises(TypeError, match="Material"):
        Simulator(GRID, ["fixed_corotated"])
    with pytest.raises(ValueError, match="mode must be one of"):
        ControlSchedule({0: torch.zeros(p.n, 2, 2, dtype=f64)}, "replace")
    sim = Simulator(GRID, [FixedCorotated()], dt=5e-4)
    with pytest.raises(ValueError, match="steps must be >= 0"):
        sim.rollout(p, -1)

    def with_(**fields):
        q = Particles(**{k: getattr(p, k) for k in ("x", "mass", "vol", "E", "nu", "material", "v", "F", "C")})
        for k, v in fields.items():
            setattr(q, k, v)
        return q

    n = p.n
    with pytest.raises(ValueError, match=r"material holds ids outside \[0, 1\)"):
        sim.rollout(with_(material=torch.ones(n, dtype=torch.int64)), 1)
    with pytest.raises(ValueError, match="material holds ids outside"):
        sim.rollout(with_(material=torch.full((n,), -1, dtype=torch.int64)), 1)
    for nu in (0.5, 0.6, -1.0):
        with pytest.raises(ValueError, match="Poisson ratio nu"):
            sim.rollout(with_(nu=torch.full((n,), nu, dtype=f64)), 1)
    with pytest.raises(ValueError, match="masses and volumes must be positive"):
        sim.rollout(with_(mass=torch.zeros(n, dtype=f64)), 1)
    with pytest.raises(ValueError, match=r"particles.E must be a \[80\] torch.float64"):
        sim.rollout(with_(E=torch.full((n,), 1e3, dtype=torch.float32)), 1)
    with pytest.raises(ValueError, match=r"particles.x must be \[N, 2\]"):
        sim.rollout(with_(x=torch.zeros(n, 3, dtype=f64)), 1)
    with pytest.raises(ValueError, match="state has 3 particles"):
        sim.rollout(p, 1, state=Particles.uniform(disk(3), 1.0, 1e-3, 1e3, 0.3).initial_state())
    with pytest.raises(ValueError, match="control at step 0 must be a"):
        ControlSchedule({0: torch.zeros(n, 4, 4, dtype=f64)}, "add")
    with pytest.raises(ValueError, match=r"control at step 0 must be a \[N, 2, 2\] tensor on this 2D simulation"):
        sim.rollout(p, 1, controls=ControlSchedule({0: torch.zeros(n, 3, 3, dtype=f64)}, "add"))  # 3D on 2D


def test_walls_and_grid_validation():
    with pytest.raises(ValueError, match="kind must be one of"):
        mpmtorch.Wall("bouncy")
    with pytest.raises(ValueError, match="band must be >= 0"):
        mpmtorch.Wall("slip", -1)
    with pytest.raises(ValueError, match="n_cells must be at least 3"):
        Grid.square(2)
    assert Walls.none().kernel_args() == ([0, 0, 0, 0], [0, 0, 0, 0])


def test_step_benchmark_rows():
    from mpmtorch.bench.step import format_table, step_benchmark

    rows = step_benchmark(grids=(16,), steps=3, threads=1, repeats=1, dtype=torch.float32)
    assert [r["backend"] for r in rows] == ["compiled", "reference"]
    keys = {"name", "backend", "n_particles", "grid", "dtype", "threads", "steps", "forward_ms",
            "forward_backward_ms", "forward_total_ms", "forward_backward_total_ms", "peak_mem_mb"}
    for r in rows:
        assert keys <= set(r) and r["name"] == "step" and r["grid"] == 16 and r["threads"] == 1
        assert r["dtype"] == "float32" and r["n_particles"] > 0 and r["forward_backward_ms"] > 0
        # 12 float32 numbers per particle-step are kept for backward (x, v, C, F; the stress is recomputed)
        assert r["peak_mem_mb"] * 1e6 >= 48 * r["n_particles"] * r["steps"]
    assert "reference / compiled" in format_table(rows)
