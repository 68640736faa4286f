"""Batches of scenes (mpmtorch.BatchedScenes): B independent scenes in one call per step agree with one-at-a-time
runs, values and gradients, to 1e-12 in float64, walls and clamps included; per-scene controls; errors name the
scene and particle.

The scenes are chosen so every tile rule really acts: bodies thrown along axis 0 (the axis the scenes are tiled
along) into slip and sticky walls, and a body thrown at a wall-less face where only the per-tile clamp keeps it out
of the next scene. One-at-a-time runs use the same simulator; the simulator's mass_threshold is given, so both use
one grid-mass threshold.
"""

from __future__ import annotations


import pytest
import torch

import mpmtorch
from mpmtorch import (BatchedScenes, FControl, FixedCorotated, Grid, MaterialControl, NeoHookean, Particles,
                      Simulator, Walls)
from mpmtorch.control import MassControl
from mpmtorch.ops.errors import OutOfGridError
from mpmtorch.physics.stability import OutOfDomainError

f64 = torch.float64
TOL = 1e-12
pytestmark = pytest.mark.usefixtures("one_thread")


def disk(n, center, radius, seed, D=2):
    gen = torch.Generator().manual_seed(seed)
    d = torch.randn(n, D, dtype=f64, generator=gen)
    d = d / d.norm(dim=1, keepdim=True) * radius * torch.rand(n, 1, dtype=f64, generator=gen) ** (1.0 / D)
    return torch.tensor(center, dtype=f64) + d


def scene(n, center, radius, vel, E, seed, material=0, D=2):
    gen = torch.Generator().manual_seed(seed + 100)
    x = disk(n, center, radius, seed, D)
    p = Particles.uniform(x, density=1.0, vol_per_particle=1e-3, E=E, nu=0.3, material=material)
    p.v = (torch.tensor(vel, dtype=f64) + 0.2 * torch.randn(n, D, dtype=f64, generator=gen)).contiguous()
    p.E = p.E * (1 + 0.2 * torch.rand(n, dtype=f64, generator=gen))  # per-particle E
    return p


def scenes_2d():
    # Different sizes, materials, stiffnesses; thrown at the high / low x faces and the floor.
    return [scene(40, (0.75, 0.5), 0.12, (5.0, 0.3), 300.0, 0),
            scene(27, (0.3, 0.35), 0.1, (-4.0, -2.0), 500.0, 1, material=1),
            scene(33, (0.5, 0.6), 0.15, (0.5, -3.0), 200.0, 2)]


def simulator(walls, out_of_domain="clamp", backend="compiled", D=2, n_cells=16):
    grid = Grid.square(n_cells) if D == 2 else Grid.cube(n_cells)
    return Simulator(grid, [FixedCorotated(), NeoHookean()], dt=5e-4, gravity=(0.0, -9.8) + (0.0,) * (D - 2),
                     walls=walls, out_of_domain=out_of_domain, backend=backend, mass_threshold=1e-12,
                     dt_policy="ignore")


def _leaves(p: Particles):
    """Differentiable copies of a scene's x, v, E."""
    x, v, E = (t.detach().clone().requires_grad_() for t in (p.x, p.v, p.E))
    return Particles(x=x, mass=p.mass, vol=p.vol, E=E, nu=p.nu, material=p.material, v=v), [x, v, E]


def _loss(finals, seed=5):
    gen = torch.Generator().manual_seed(seed)
    total = 0.0
    for f in finals:
        for t in (f.x, f.v, f.F):
            total = total + (torch.randn(t.shape, dtype=f64, generator=gen) * t).sum()
    return total


def _compare(sim, scenes, steps, controls=None, tol=TOL):
    """Batched and one-at-a-time final states and gradients (wrt x, v, E and the controls) agree within tol."""
    batch = BatchedScenes(sim)
    leaves_b = [_leaves(p) for p in scenes]
    ctrl_b = None if controls is None else [c() for c in controls]
    finals = batch([p for p, _ in leaves_b], steps, ctrl_b)
    wrt_b = [t for _, ts in leaves_b for t in ts] + ([] if ctrl_b is None else
                                                     [u for c in ctrl_b for u in c.parameters()])
    grads_b = torch.autograd.grad(_loss(finals), wrt_b)

    leaves_1 = [_leaves(p) for p in scenes]
    ctrl_1 = None if controls is None else [c() for c in controls]
    singles = [sim.rollout(p, steps, None if ctrl_1 is None else ctrl_1[b]).final
               for b, (p, _) in enumerate(leaves_1)]
    wrt_1 = [t for _, ts in leaves_1 for t in ts] + ([] if ctrl_1 is None else
                                                     [u for c in ctrl_1 for u in c.parameters()])
    grads_1 = torch.autograd.grad(_loss(singles), wrt_1)

    for fb, f1 in zip(finals, singles):
        for name in ("x", "v", "C", "F"):
            a, e = getattr(fb, name), getattr(f1, name)
            assert (a - e).abs().max() <= tol * max(1.0, e.abs().max()), name
    for gb, g1 in zip(grads_b, grads_1):
        assert (gb - g1).abs().max() <= tol * max(1.0, g1.abs().max())
    return finals, singles


@pytest.mark.parametrize("walls", [Walls.all("slip", 3), Walls.all("sticky", 2), Walls.none()],
                         ids=["slip", "sticky", "clamp"])
@pytest.mark.parametrize("backend", ["compiled", "reference"])
def test_batched_2d_matches_one_at_a_time(walls, backend):
    sim = simulator(walls, backend=backend)
    finals, _ = _compare(sim, scenes_2d(), steps=60)
    if walls == Walls.none():
        # Scene 0 was thrown at the high x face, where the next scene's tile starts: the per-tile clamp held it.
        hi = sim.grid.origin[0] + (sim.grid.res[0] - 1.5 - 1e-3) * sim.grid.dx
        assert float(finals[0].x[:, 0].detach().max()) == pytest.approx(hi, abs=1e-12)


def test_batched_order3_and_error_mode_matches():
    sim = Simulator(Grid.square(16), [FixedCorotated(), NeoHookean()], dt=5e-4, gravity=(0.0, -9.8),
                    walls=Walls.all("slip", 3), order=3,
                    out_of_domain="error", mass_threshold=1e-12, dt_policy="ignore")
    _compare(sim, scenes_2d()[:2], steps=40)


def test_batched_3d_matches_one_at_a_time():
    sim = simulator(Walls.all("slip", 2), D=3, n_cells=8)
    scenes = [scene(20, (0.7, 0.5, 0.5), 0.15, (4.0, 0.0, 0.5), 300.0, 0, D=3),
              scene(15, (0.4, 0.4, 0.5), 0.12, (-3.0, -1.0, 0.0), 400.0, 1, D=3)]
    _compare(sim, scenes, steps=20)


def test_batched_per_scene_controls_match():
    sim = simulator(Walls.all("slip", 3))
    scenes = scenes_2d()
    gen = torch.Generator().manual_seed(3)
    U = [0.05 * torch.randn(p.n, 2, 2, dtype=f64, generator=gen) for p in scenes]
    s_mat = [0.3 * torch.randn(p.n, 2, dtype=f64, generator=gen) for p in scenes]
    s_mass = [0.3 * torch.randn(p.n, dtype=f64, generator=gen) for p in scenes]

    def controls(b):
        p = scenes[b]

        def make():
            f = FControl({0: U[b].clone().requires_grad_(), 20: U[b].flip(0).clone().requires_grad_()}, "add")
            m = MaterialControl(p.E, p.nu, {10: s_mat[b].clone().requires_grad_()}, max_log_ratio=1.0)
            w = MassControl(p.mass, {0: s_mass[b].clone().requires_grad_()}, conserve=True)
            return mpmtorch.Controls([f, m, w])
        return make

    _compare(sim, scenes, steps=40, controls=[controls(b) for b in range(len(scenes))])


def test_one_control_over_the_batch_and_kept_states():
    sim = simulator(Walls.all("slip", 3))
    scenes = scenes_2d()
    n = sum(p.n for p in scenes)
    U = FControl({0: 0.02 * torch.ones(n, 2, 2, dtype=f64)}, "add")
    run = BatchedScenes(sim).rollout(scenes, 10, U, keep=[5])
    single = sim.rollout(scenes[1], 10, FControl({0: 0.02 * torch.ones(scenes[1].n, 2, 2, dtype=f64)}, "add"),
                         keep=[5])
    assert (run.finals[1].x - single.final.x).abs().max() < TOL
    assert (run.states[5][1].x - single.states[5].x).abs().max() < TOL


def test_a_particle_leaving_its_tile_is_an_error_naming_scene_and_particle():
    sim = simulator(Walls.none(), out_of_domain="error")
    scenes = scenes_2d()
    with pytest.raises(OutOfDomainError, match=r"scene 0's particle \d+ left its scene's grid \(tile\)"):
        BatchedScenes(sim)(scenes, 60)
    bad = scenes_2d()
    bad[2].x = bad[2].x.clone()
    bad[2].x[4, 0] = 1.02  # inside the tiled grid (in scene 3's place), outside scene 2's own grid
    with pytest.raises(ValueError, match=r"scene 2's particle 4 starts outside its grid"):
        BatchedScenes(sim)(bad, 1)


def test_the_op_refuses_a_stencil_across_a_tile_face():
    """Called directly, the substep op with tiles=2 refuses a particle whose stencil spans both tiles."""
    res = [34, 17]  # two 17-node tiles along axis 0
    dx = 1.0 / 16
    x = torch.tensor([[0.3, 0.5], [16.6 * dx, 0.5]], dtype=f64)  # the second straddles the face at node 17
    n = x.shape[0]
    args = (x, torch.zeros(n, 2, dtype=f64), torch.zeros(n, 2, 2, dtype=f64),
            torch.eye(2, dtype=f64).expand(n, 2, 2).contiguous(), torch.zeros(n, 2, 2, dtype=f64),
            torch.ones(n, dtype=f64), torch.ones(n, dtype=f64), [0.0, 0.0], dx, res, 2, 1e-4, [0.0, 0.0], 0.0, 0.0,
            [0] * 4, [0] * 4, False)
    for backend in ("compiled", "reference"):
        mpmtorch.substep(*args, 1, backend=backend)  # one scene: inside the grid
        with pytest.raises(OutOfGridError, match="particle 1"):
            mpmtorch.substep(*args, 2, backend=backend)
    with pytest.raises(ValueError, match="tiles 3 must divide res"):
        mpmtorch.substep(*args, 3)


def test_batched_refuses_mixed_controls_and_bad_scenes():
    sim = simulator(Walls.all("slip", 3))
    scenes = scenes_2d()
    with pytest.raises(ValueError, match="a list of 3 controls"):
        BatchedScenes(sim)(scenes, 1, [None, None])
    with pytest.raises(ValueError, match="every scene a control"):
        BatchedScenes(sim)(scenes, 1, [FControl.every(5, 10, scenes[0].n, dtype=f64), None, None])
    with pytest.raises(ValueError, match="mode"):
        BatchedScenes(sim)(scenes, 1, [FControl.every(5, 10, p.n, mode=m, dtype=f64)
                                       for p, m in zip(scenes, ("add", "add", "multiply"))])
    with pytest.raises(TypeError, match="list of mpmtorch Particles"):
        BatchedScenes(sim)(scenes[0], 1)


class _Net(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(4, 4).to(f64)

    def forward(self, F, mu, lam):
        return 0.01 * self.lin(F.reshape(-1, 4)).reshape(-1, 2, 2)


def test_batched_scene_module_conventions():
    """The simulator's parameters (a torch material's network) are the batch's, and its gradient through a batch
    equals the sum over one-at-a-time runs."""
    from mpmtorch import TorchStress
    sim = Simulator(Grid.square(16), [FixedCorotated(), TorchStress(_Net())], dt=5e-4, mass_threshold=1e-12,
                    dt_policy="ignore")
    batch = BatchedScenes(sim)
    assert [p for p in batch.parameters()] == [p for p in sim.parameters()]
    scenes = scenes_2d()
    for p in scenes:
        p.material = torch.ones_like(p.material)
    params = list(sim.parameters())
    g_b = torch.autograd.grad(_loss(batch(scenes, 10)), params)
    g_1 = torch.autograd.grad(_loss([sim(p, 10) for p in scenes]), params)
    for a, e in zip(g_b, g_1):
        assert (a - e).abs().max() <= TOL * max(1.0, e.abs().max())


def test_batched_bench_rows():
    """The benchmark's rows (tiny: B = 1, 2; 2 steps): the keys the README's table reads, positive times."""
    from mpmtorch.bench.batched import batched_rows, format_table
    rows = batched_rows(batches=(1, 2), n_cells=16, steps=2, repeats=1)
    assert [r["B"] for r in rows] == [1, 2] and all(r["name"] == "batched_scenes" for r in rows)
    for r in rows:
        assert r["forward_loop_ms"] > 0 and r["forward_batched_cpu_ms"] > 0 and r["goal_speedup"] == r["B"] / 2
        assert r["forward_backward_speedup"] > 0 and r["per_scene_step_us_batched"] > 0
    assert "goal B/2" in format_table(rows)


def _tiled_op_inputs(seed=0):
    """Two 17-node tiles along axis 0, three particles in each (near the sticky walls), float64."""
    gen = torch.Generator().manual_seed(seed)
    dx = 1.0 / 16
    local = torch.tensor([[0.2, 0.3], [0.5, 0.5], [0.78, 0.7]], dtype=f64)
    x = torch.cat([local, local + torch.tensor([17 * dx, 0.0], dtype=f64)])
    n = x.shape[0]
    tensors = (x, torch.randn(n, 2, dtype=f64, generator=gen), 0.3 * torch.randn(n, 2, 2, dtype=f64, generator=gen),
               torch.eye(2, dtype=f64) + 0.1 * torch.randn(n, 2, 2, dtype=f64, generator=gen),
               torch.randn(n, 2, 2, dtype=f64, generator=gen), 0.5 + torch.rand(n, dtype=f64, generator=gen),
               0.5 + torch.rand(n, dtype=f64, generator=gen))
    tail = ([0.0, 0.0], dx, [34, 17], 2, 1e-3, [0.0, -9.8], 0.5, 1e-9, [2, 2, 2, 2], [4, 4, 4, 4], False, 2)
    return tensors, tail


def test_tiled_substep_opcheck_and_gradcheck():
    """The substep op with tiles = 2: schema, fake kernel and autograd registration (opcheck), its hand-written
    backward against finite differences (float64 gradcheck; sticky walls 4 nodes thick act on both tiles), and the
    same values as the two tiles run as separate one-scene calls."""
    tensors, tail = _tiled_op_inputs()
    torch.library.opcheck(torch.ops.mpmtorch.substep.default, (*tensors, *tail))
    leaves = tuple(t.clone().requires_grad_() for t in tensors)
    assert torch.autograd.gradcheck(lambda *ts: mpmtorch.substep(*ts, *tail), leaves, eps=1e-6, atol=1e-8)
    both = mpmtorch.substep(*tensors, *tail)
    single_tail = (tail[0], tail[1], [17, 17], *tail[3:11], 1)
    shift = torch.tensor([17 / 16, 0.0], dtype=f64)
    for b, sl in enumerate((slice(0, 3), slice(3, 6))):
        ts = [t[sl].contiguous() for t in tensors]
        ts[0] = (ts[0] - b * shift).contiguous()
        one = mpmtorch.substep(*ts, *single_tail)
        assert (both[0][sl] - b * shift - one[0]).abs().max() < TOL
        for k in (1, 2, 3):
            assert (both[k][sl] - one[k]).abs().max() < TOL


def test_simulator_over_a_list_of_scenes():
    """sim([scene, ...], T, controls) is the batch: one final State per scene; the simulator's state_dict and
    deepcopy are unaffected by the batch it keeps."""
    import copy
    sim = simulator(Walls.all("slip", 3))
    scenes = scenes_2d()
    keys = set(sim.state_dict())
    finals = sim(scenes, 10, [FControl.every(5, 10, p.n, dtype=f64, requires_grad=False) for p in scenes])
    assert len(finals) == 3 and all(f.n == p.n for f, p in zip(finals, scenes))
    assert (finals[2].x - sim(scenes[2], 10).x).abs().max() < TOL
    assert set(sim.state_dict()) == keys
    twin = copy.deepcopy(sim)
    assert (twin(scenes, 10)[0].x - finals[0].x).abs().max() < TOL
