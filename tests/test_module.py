"""The simulator as a torch module in other pipelines: forward, parameters, state_dict, deepcopy, .to, Particles.to;
the host reads of a step (check_every batches them, with the same errors) and torch.compile of a step."""

from __future__ import annotations

import copy
import io
import math

import pytest
import torch
from torch import nn

from mpmtorch import (ControlSchedule, FixedCorotated, Grid, NonFiniteError, OutOfDomainError, Particles, Simulator,
                      State, TorchStress, Walls)
from mpmtorch.bench.module import HostReads, compile_rows, format_table, host_read_rows, host_reads_per_step, \
    step_function

GRID = Grid.square(16)
f64 = torch.float64
SIMULATOR_PY = "mpmtorch/physics/simulator.py"

pytestmark = pytest.mark.usefixtures("one_thread")


def disk(n: int = 64, center=(0.5, 0.55), radius: float = 0.18, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    th = 2 * math.pi * torch.rand(n, dtype=f64, generator=gen)
    r = radius * torch.rand(n, dtype=f64, generator=gen).sqrt()
    return torch.stack([center[0] + r * th.cos(), center[1] + r * th.sin()], 1)


def body(n: int = 64, v=(0.0, 0.0), dtype=f64) -> Particles:
    p = Particles.uniform(disk(n).to(dtype), 1.0, GRID.dx ** 2 / 4, 500.0, 0.3)
    gen = torch.Generator().manual_seed(3)
    d = p.x - torch.tensor([0.5, 0.55], dtype=dtype)
    p.v = (torch.tensor(v, dtype=dtype) + 2.0 * torch.stack([-d[:, 1], d[:, 0]], 1)
           + 0.2 * torch.randn(n, 2, generator=gen, dtype=f64).to(dtype))
    return p


class MLPStress(nn.Module):
    """tau = s(I1, J) (F F^T - I) + p(J) I: a small network of the invariants, isotropic by construction."""

    def __init__(self, hidden: int = 8, seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        self.net = nn.Sequential(nn.Linear(2, hidden), nn.Tanh(), nn.Linear(hidden, 2))

    def forward(self, F, mu, lam):
        J = F[:, 0, 0] * F[:, 1, 1] - F[:, 0, 1] * F[:, 1, 0]
        b = F @ F.transpose(1, 2)
        inv = torch.stack([b.diagonal(dim1=1, dim2=2).sum(-1) - 2.0, J - 1.0], -1)
        out = 100.0 * self.net(inv.to(self.net[0].weight.dtype)).to(F.dtype)
        eye = torch.eye(2, dtype=F.dtype, device=F.device)
        return out[:, :1, None] * (b - eye) + out[:, 1:, None] * (J - 1.0)[:, None, None] * eye


def mlp_sim(seed: int = 0, **kw) -> Simulator:
    kw = {"dt": 5e-4, "gravity": (0.0, -9.8), **kw}
    return Simulator(GRID, [FixedCorotated(), TorchStress(MLPStress(seed=seed))], **kw)


def two_materials(p: Particles) -> Particles:
    p.material = (torch.arange(p.n) % 2).to(torch.int64)
    return p


# ------------------------------------------------------------------------------------------------ nn.Module


def test_forward_is_the_final_state_of_a_rollout():
    p = body()
    sim = Simulator(GRID, dt=5e-4, gravity=(0.0, -9.8))
    final = sim(p, 20)
    assert isinstance(final, State) and torch.equal(final.x, sim.rollout(p, 20).final.x)
    # From a State: the particles give the constants; the controls act at absolute steps.
    mid = sim(p, 8)
    ctrl = ControlSchedule({12: 1.01 * torch.eye(2, dtype=f64).expand(p.n, 2, 2).clone()}, "multiply")
    assert torch.equal(sim(mid, 12, ctrl, particles=p, start_step=8).x, sim(p, 20, ctrl).x)
    with pytest.raises(TypeError, match="needs particles="):
        sim(mid, 3)
    with pytest.raises(TypeError, match="Particles or a State"):
        sim(p.x, 3)
    # A differentiable layer.
    x = p.x.clone().requires_grad_()
    q = Particles(x=x, mass=p.mass, vol=p.vol, E=p.E, nu=p.nu, material=p.material, v=p.v)
    sim(q, 10).x.square().sum().backward()
    assert x.grad is not None and float(x.grad.abs().max()) > 0


def test_torch_stress_parameters_are_the_simulators():
    sim = mlp_sim()
    names = [n for n, _ in sim.named_parameters()]
    assert names == ["materials.1.fn.net.0.weight", "materials.1.fn.net.0.bias", "materials.1.fn.net.2.weight",
                     "materials.1.fn.net.2.bias"]
    p = two_materials(body())
    sim.to(f64)
    sim(p, 10).x.square().sum().backward()
    assert all(q.grad is not None and bool(torch.isfinite(q.grad).all()) for q in sim.parameters())
    assert any(float(q.grad.abs().max()) > 0 for q in sim.parameters())


def test_state_dict_round_trip_gives_identical_rollouts():
    p = two_materials(body())
    sim = mlp_sim(seed=0, drag=0.5, walls=Walls.all("sticky", 2), min_J=1e-6).to(f64)
    sd = sim.state_dict()
    assert set(sd) == {"_extra_state", "materials.1.fn.net.0.weight", "materials.1.fn.net.0.bias",
                       "materials.1.fn.net.2.weight", "materials.1.fn.net.2.bias"}
    buf = io.BytesIO()
    torch.save(sd, buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=True)  # plain numbers and strings only
    # A fresh simulator with other weights and other scene constants: loading restores both.
    fresh = mlp_sim(seed=1, dt=1e-4, gravity=(0.0, 0.0)).to(f64)
    assert not torch.equal(fresh(p, 15).x, sim(p, 15).x)
    fresh.load_state_dict(loaded)
    assert (fresh.dt, fresh.gravity, fresh.drag, fresh.walls, fresh.min_J) == (sim.dt, sim.gravity, sim.drag,
                                                                                sim.walls, sim.min_J)
    assert torch.equal(fresh(p, 15).x, sim(p, 15).x)
    bad = dict(loaded, _extra_state={"dt": 1.0})
    with pytest.raises(ValueError, match="saved scene constants"):
        fresh.load_state_dict(bad)


def test_deepcopy_is_independent():
    p = two_materials(body())
    sim = mlp_sim().to(f64)
    before = sim(p, 10).x
    twin = copy.deepcopy(sim)
    assert torch.equal(twin(p, 10).x, before)
    with torch.no_grad():
        for q in twin.parameters():
            q.mul_(3.0)
    twin.gravity = (0.0, 0.0)
    assert torch.equal(sim(p, 10).x, before) and not torch.equal(twin(p, 10).x, before)
    assert all(a.data_ptr() != b.data_ptr() for a, b in zip(sim.parameters(), twin.parameters()))


def test_to_float64_then_rollout_in_float64():
    p32 = two_materials(body(dtype=torch.float32))
    sim = mlp_sim()  # float32 network
    x32 = sim(p32, 10).x
    assert x32.dtype == torch.float32
    sim.to(torch.float64)
    assert all(q.dtype == f64 for q in sim.parameters())
    p64 = p32.to(torch.float64)
    x64 = sim(p64, 10).x
    assert x64.dtype == f64 and float((x64 - x32.double()).detach().abs().max()) < 1e-4


def test_particles_and_state_to():
    p = body()
    p.F = torch.eye(2, dtype=f64).expand(p.n, 2, 2).clone()
    q = p.to(torch.float32)
    assert q.x.dtype == q.v.dtype == q.F.dtype == q.E.dtype == torch.float32 and q.C is None
    assert q.material.dtype == torch.int64 and p.x.dtype == f64  # the original is unchanged
    assert p.to(dtype=torch.float32).x.dtype == torch.float32 and p.to("cpu").x.dtype == f64
    x = p.x.clone().requires_grad_()
    r = Particles(x=x, mass=p.mass, vol=p.vol, E=p.E, nu=p.nu, material=p.material)
    r.to(torch.float32).x.sum().backward()  # differentiable
    assert torch.equal(x.grad, torch.ones_like(x))
    s = Simulator(GRID).initial_state(p).to(torch.float32)
    assert s.F.dtype == torch.float32 and s.to("cpu", torch.float64).x.dtype == f64


# ------------------------------------------------------------------------------------------------ host reads


def failing_scenes():
    """(name, sim kwargs, particles, controls): scenes whose rollout fails a check at a known step."""
    p = body()
    crush = ControlSchedule({6: 0.01 * torch.eye(2, dtype=f64).expand(p.n, 2, 2).clone()}, "multiply")

    def nan_below_half(F, mu, lam):
        J = F[:, 0, 0] * F[:, 1, 1] - F[:, 0, 1] * F[:, 1, 0]
        return torch.where((J < 0.5)[:, None, None], torch.full_like(F, math.nan), torch.zeros_like(F))

    half = ControlSchedule({5: 0.5 * torch.eye(2, dtype=f64).expand(p.n, 2, 2).clone()}, "multiply")
    return [
        ("outside", dict(walls=Walls.none(), out_of_domain="error"), body(v=(-50.0, 0.0)), None),
        ("crushed", dict(min_J=1e-3), p, crush),
        ("non-finite", dict(materials=[TorchStress(nan_below_half)]), p, half),
    ]


@pytest.mark.parametrize("backend", ["compiled", "reference"])
def test_batched_checks_raise_the_same_errors(backend):
    """check_every=K or 0 reads the checks once per K steps / rollout, and a failure replays its window, so the
    error, its step and last_good_state are those of the default check after every step, also with gradients and
    checkpointed segments."""
    for name, kw, p, ctrl in failing_scenes():
        materials = kw.pop("materials", [FixedCorotated()])

        def run(check_every, **opts):
            sim = Simulator(GRID, materials, dt=5e-4, dt_policy="ignore", backend=backend, check_every=check_every,
                            **kw)
            with pytest.raises((NonFiniteError, OutOfDomainError)) as info:
                sim.rollout(p, 40, ctrl, **opts)
            return info.value

        ref = run(1)
        assert ref.step > 0, name
        for check_every, opts in ((4, {}), (0, {}), (3, {"checkpoint_every": 5})):
            err = run(check_every, **opts)
            assert (type(err), str(err), err.step, err.quantity) == (type(ref), str(ref), ref.step, ref.quantity)
            assert torch.equal(err.last_good_state.x, ref.last_good_state.x), (name, check_every)


@pytest.mark.parametrize("backend", ["compiled", "reference"])
def test_batched_checks_change_no_result(backend):
    p = body()
    ctrl = ControlSchedule.every(5, 20, p.n, "multiply")
    out = {}
    for check_every in (1, 3, 0):
        sim = Simulator(GRID, dt=5e-4, backend=backend, out_of_domain="error", min_J=1e-6, check_every=check_every)
        x = p.x.clone().requires_grad_()
        q = Particles(x=x, mass=p.mass, vol=p.vol, E=p.E, nu=p.nu, material=p.material, v=p.v)
        final = sim.rollout(q, 20, ctrl, checkpoint_every=6).final
        final.x.square().sum().backward()
        out[check_every] = (final.x.detach(), x.grad)
    for k in (3, 0):
        assert torch.equal(out[k][0], out[1][0]) and torch.equal(out[k][1], out[1][1])
    with pytest.raises(ValueError, match="check_every must be an int >= 0"):
        Simulator(GRID, check_every=-1)


def test_host_reads_of_a_step():
    """The simulator layer reads its checks once per step by default (it read each of v, C, F, x: 4), once per
    rollout with check_every=0, and nothing per step where no check applies (compiled backend, elastic)."""
    p = body()
    for backend, check_every, expected in (("compiled", 1, 0), ("reference", 1, 1), ("reference", 0, 0)):
        sim = Simulator(GRID, dt=5e-4, backend=backend, check_every=check_every)
        where = host_reads_per_step(sim, p)
        ours = sum(v for k, v in where.items() if k.startswith(SIMULATOR_PY))
        assert ours == expected, (backend, check_every, dict(where))
        if backend == "compiled":
            assert not where
    # All checks on: one read per step, or none with check_every=0 (one per rollout).
    kw = dict(dt=5e-4, backend="reference", out_of_domain="error", min_J=1e-6)
    for check_every, expected in ((1, 1), (5, 0.25), (0, 0)):
        where = host_reads_per_step(Simulator(GRID, **kw, check_every=check_every), p, steps=4)
        assert sum(v for k, v in where.items() if k.startswith(SIMULATOR_PY)) == expected, check_every
    # The set-up of a rollout (particle checks, mass threshold, material counts) is one read.
    sim = Simulator(GRID, dt=5e-4, dt_policy="ignore")
    with HostReads() as reads:
        sim.prepare(p)
    assert reads.count == 1, dict(reads.where)


def test_module_bench_rows():
    """The bench's rows; its compile row (eager backend here: tracing only) shows that a reference step has no
    graph break (the reference twin's checks are assert ops while torch.compile traces) and traces fullgraph."""
    rows = host_read_rows(n_cells=16)
    assert [(r["backend"], r["check_every"]) for r in rows] == [("compiled", 1), ("compiled", 0),
                                                                ("reference", 1), ("reference", 0)]
    assert rows[0]["reads_per_step"] == 0 and rows[2]["reads_per_step"] == rows[3]["reads_per_step"] + 1
    rows += compile_rows(n_cells=16, steps=2, repeats=1, backend="eager")
    c = rows[-1]
    assert c["name"] == "compile_step" and c["forward_eager_ms"] > 0 and c["forward_backward_compiled_ms"] > 0
    assert c["break_at"] == [] and c["graph_breaks"] == 0 and c["fullgraph"] == "yes", c
    assert "compile step" in format_table(rows)


# ------------------------------------------------------------------------------------------------ torch.compile


def _prepared(backend: str):
    p = two_materials(body())
    sim = Simulator(GRID, [FixedCorotated(), TorchStress(MLPStress())], dt=5e-4, gravity=(0.0, -9.8),
                    backend=backend, out_of_domain="error", min_J=1e-6, check_every=0).to(f64)
    return sim, sim.prepare(p), sim.initial_state(p)


@pytest.mark.parametrize("backend", ["reference", "compiled"])
def test_a_step_compiles_fullgraph(backend):
    """fullgraph=True: a step (stress, substep, torch-stress network, check flags) with no host read and no graph
    break. The compiled ops are opaque to dynamo (fake kernels); the reference twin's checks become assert ops while
    torch.compile traces (mpmtorch/ops/reference.py)."""
    import torch._dynamo

    sim, b, s = _prepared(backend)
    step = step_function(sim, b)
    torch._dynamo.reset()
    try:
        compiled = torch.compile(step, fullgraph=True, backend="eager")
        got = compiled(s.x, s.v, s.C, s.F)
    finally:
        torch._dynamo.reset()
    for a, e in zip(got, step(s.x, s.v, s.C, s.F)):
        assert torch.equal(a, e)


def test_a_compiled_reference_step_still_checks():
    """Under torch.compile(fullgraph=True) a reference step's inside check is an assert op: a particle outside the
    grid is a RuntimeError naming the op and the check (eagerly: the typed OutOfGridError naming the particle)."""
    import torch._dynamo

    from mpmtorch.ops.errors import OutOfGridError
    sim, b, s = _prepared("reference")
    step = step_function(sim, b)
    x = s.x.clone()
    x[3, 0] = -0.5
    torch._dynamo.reset()
    try:
        compiled = torch.compile(step, fullgraph=True, backend="aot_eager")
        with pytest.raises(RuntimeError, match=r"mpmtorch.reference.substep: a particle's B-spline stencil is "
                                               r"outside the grid"):
            compiled(x, s.v, s.C, s.F)
    finally:
        torch._dynamo.reset()
    with pytest.raises(OutOfGridError, match="particle 3"):
        step(x, s.v, s.C, s.F)


def test_a_compiled_step_matches_eager():
    """torch.compile(fullgraph=True) (aot_eager traces the backward too) of a reference step gives the eager values
    and gradients, the network's parameters included."""
    import torch._dynamo

    sim, b, s = _prepared("reference")
    step = step_function(sim, b)
    torch._dynamo.reset()
    compiled = torch.compile(step, backend="aot_eager", fullgraph=True)

    def run(fn):
        x = s.x.detach().clone().requires_grad_()
        state = (x, s.v, s.C, s.F)
        for _ in range(3):
            *state, flags = fn(*state)
        params = list(sim.parameters())
        grads = torch.autograd.grad(state[0].square().sum() + state[3].sum(), [x] + params)
        return state, flags, grads

    try:
        ce, fe, ge = run(step)
        cc, fc, gc = run(compiled)
    finally:
        torch._dynamo.reset()
    assert not bool(fc.any()) and torch.equal(fc, fe)
    for a, e in zip(list(cc) + list(gc), list(ce) + list(ge)):
        torch.testing.assert_close(a, e, rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------------------------------------ app


def test_app_device_option(tmp_path):
    """sim.device=cpu|cuda in the Hydra apps: a bad value fails the config check, cuda without a CUDA device is
    refused with the reason before any work."""
    import os

    from hydra import compose, initialize_config_dir

    from mpmtorch.app import build
    from mpmtorch.app.config import ConfigError, register_configs, validate_common
    from mpmtorch.app.simulate import run_simulate

    register_configs()
    config_dir = os.path.abspath(os.path.join(os.path.dirname(build.__file__), "..", "configs"))

    def cfg(*overrides):
        with initialize_config_dir(config_dir=config_dir, version_base="1.3"):
            return compose(config_name="simulate", overrides=["sim.n_cells=16", "sim.steps=2", *overrides])

    assert cfg().sim.device == "cpu" and build.make_device("cpu") == torch.device("cpu")
    with pytest.raises(ConfigError, match=r"sim\.device"):
        validate_common(cfg("sim.device=tpu"))
    with pytest.raises(ValueError, match="sim.device must be one of"):
        build.make_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="sim.device=cuda: no CUDA device"):
            run_simulate(cfg("sim.device=cuda"), str(tmp_path / "run"))
