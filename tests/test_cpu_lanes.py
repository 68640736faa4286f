"""The CPU substep's SIMD passes (csrc/cpu/transfer_lanes.h: P2G, G2P with advection and F update, and their VJPs, for
blocks of 8 float32 or 4 float64 particles in AVX2 lanes; the scalar loops at the baseline level). Particle counts that
leave the last block part-filled, 2D and 3D, both spline orders, clamped moves and tiled grids, stress tensors and the
built-in materials, against the pure-torch twin; the non-finite report names the particle, whichever lane it
sits in; the fixed-corotated stress op in lanes (csrc/cpu/stress_lanes.h, 2D and 3D) gives each particle the bits
it gets alone; and the binning in lanes (csrc/cpu/stencils_cpu.h) gives the scalar loop's schedule."""
import functools
import math

import pytest
import torch

import mpmtorch
from mpmtorch.ops import errors
from mpmtorch.ops.stencil import margins

from conftest import REL_TOL, assert_close

pytestmark = pytest.mark.usefixtures("one_thread")

DT = 1e-3


def _scene(n: int, dim: int, order: int, dtype: torch.dtype, seed: int, res: int = 10, tiles: int = 1):
    """n random particles inside a res^dim grid (res * tiles nodes along axis 0), velocities large enough that the
    clamp acts on some of them within one step."""
    gen = torch.Generator().manual_seed(seed)
    lo, hi = margins(order)
    dx = 1.0 / 16.0
    res_all = [res * tiles] + [res] * (dim - 1)
    xi = lo + 1e-3 + torch.rand(n, dim, generator=gen, dtype=torch.float64) * (res - hi - lo - 2e-3)
    xi[:, 0] += res * torch.randint(0, tiles, (n,), generator=gen).double()
    x = (0.25 + xi * dx).to(dtype)
    f = dict(dtype=dtype)
    tensors = dict(
        x=x, v=(torch.randn(n, dim, generator=gen, dtype=torch.float64) * 40.0).to(dtype),
        C=(torch.randn(n, dim, dim, generator=gen, dtype=torch.float64) * 3.0).to(dtype),
        F=(torch.eye(dim, dtype=torch.float64) + 0.1 * torch.randn(n, dim, dim, generator=gen, dtype=torch.float64)).to(dtype),
        stress=(torch.randn(n, dim, dim, generator=gen, dtype=torch.float64) * 10.0).to(dtype),
        mass=torch.rand(n, generator=gen, dtype=torch.float64).to(dtype) + 0.5,
        vol=torch.full((n,), dx ** dim / 4, **f))
    kw = dict(origin=[0.25] * dim, dx=dx, res=res_all, order=order, dt=DT, gravity=[0.0, -9.8, 0.0][:dim], drag=0.0,
              mass_threshold=1e-9, wall_kind=[2] * (2 * dim), wall_band=[2] * (2 * dim), clamp=True, tiles=tiles)
    return tensors, kw


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("order", [2, 3], ids=["quadratic", "cubic"])
@pytest.mark.parametrize("dim", [2, 3], ids=["2d", "3d"])
@pytest.mark.parametrize("n", [1, 3, 5, 11, 19])
def test_part_filled_blocks_match_the_twin(n, dim, order, dtype):
    tensors, kw = _scene(n, dim, order, dtype, seed=n + 10 * dim + order)
    got = mpmtorch.substep(*tensors.values(), **kw)
    want = mpmtorch.substep(*tensors.values(), **kw, backend="reference")
    for name, a, b in zip(("x_new", "v_new", "C_new", "F_new"), got, want):
        assert_close(a, b, tol=4 * REL_TOL[dtype], what=f"{name} n={n}")
    # Lanes past n repeat the last particle and are not written: outputs hold exactly n rows, each finite.
    assert all(o.shape[0] == n and bool(torch.isfinite(o).all()) for o in got)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
def test_clamped_and_tiled_moves_match_the_twin(dtype):
    tensors, kw = _scene(37, 2, 2, dtype, seed=5, tiles=3)
    tensors["v"] = tensors["v"] * 5.0  # ~3 cells in one step: most particles hit their own tile's clamp box
    got = mpmtorch.substep(*tensors.values(), **kw)
    want = mpmtorch.substep(*tensors.values(), **kw, backend="reference")
    moved = (tensors["x"] + DT * got[1]).to(torch.float64)
    assert bool((moved - got[0].double()).abs().max() > 1e-3), "no particle was clamped"
    for name, a, b in zip(("x_new", "v_new", "C_new", "F_new"), got, want):
        assert_close(a, b, tol=4 * REL_TOL[dtype], what=name)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("lost", [0, 6, 17])
def test_a_non_finite_result_names_its_particle_in_any_lane(lost, dtype):
    """Particle `lost` sits alone, far from the others, with an infinite C: only its own v', C', F' become
    non-finite, and the error names it (lanes 0, 6 and 1 of their blocks; 17 is in the part-filled last block)."""
    tensors, kw = _scene(19, 2, 2, dtype, seed=3, res=24)
    x = tensors["x"].double()
    x[:, 0] = 0.25 + (2.0 + torch.rand(19, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 4.0) / 16
    x[lost] = torch.tensor([0.25 + 18.0 / 16, 0.25 + 12.0 / 16], dtype=torch.float64)
    tensors["x"] = x.to(dtype)
    tensors["C"][lost] = math.inf
    with pytest.raises(errors.NonFiniteOutputError) as info:
        mpmtorch.substep(*tensors.values(), **kw)
    assert info.value.index == lost


def _grads(fn, tensors: dict, names: tuple, kw: dict, seed: int) -> dict:
    leaves = {k: (t.clone().requires_grad_(True) if k in names else t) for k, t in tensors.items()}
    out = fn(*leaves.values(), **kw)
    gen = torch.Generator().manual_seed(seed)
    loss = sum((o * torch.randn(o.shape, generator=gen, dtype=o.dtype)).sum() for o in out)
    return dict(zip(names, torch.autograd.grad(loss, [leaves[k] for k in names])))


@pytest.mark.parametrize("stress", ["tensor", "mixed", "corotated"])
@pytest.mark.parametrize("order", [2, 3], ids=["quadratic", "cubic"])
@pytest.mark.parametrize("dim", [2, 3], ids=["2d", "3d"])
@pytest.mark.parametrize("n", [1, 5, 19])
def test_part_filled_blocks_backward_matches_the_twin(n, dim, order, stress):
    """The backward's recomputed P2G, its G2P VJP and P2G VJP passes run in lanes too: float64 gradients of every
    input against autograd through the twin. `stress`: a stress tensor, or the built-in materials, mixed or all
    fixed-corotated (a 2D block of those evaluates the stress and its VJP in lanes; one particle's F is a reflection,
    where the closest rotation is singular and R = I is selected)."""
    tensors, kw = _scene(n, dim, order, torch.float64, seed=n + 7 * dim + order)
    if stress != "tensor":
        del tensors["stress"]
        mass, vol = tensors.pop("mass"), tensors.pop("vol")
        gen = torch.Generator().manual_seed(n)
        material = (torch.randint(0, 3, (n,), generator=gen, dtype=torch.int32) if stress == "mixed"
                    else torch.zeros(n, dtype=torch.int32))
        if stress == "corotated":
            tensors["F"][n // 2] = torch.diag(torch.tensor([1.0] + [-1.0] + [1.0] * (dim - 2), dtype=torch.float64))
        tensors.update(mu=torch.rand(n, generator=gen, dtype=torch.float64) * 50 + 10,
                       lam=torch.rand(n, generator=gen, dtype=torch.float64) * 50 + 10,
                       material=material, mass=mass, vol=vol)
        fn, names = mpmtorch.substep_elastic, ("x", "v", "C", "F", "mu", "lam", "mass", "vol")
    else:
        fn, names = mpmtorch.substep, ("x", "v", "C", "F", "stress", "mass", "vol")
    for name, a, b in zip(("x_new", "v_new", "C_new", "F_new"), fn(*tensors.values(), **kw),
                          fn(*tensors.values(), **kw, backend="reference")):
        assert_close(a, b, tol=4 * REL_TOL[torch.float64], what=f"{name} n={n}")
    got = _grads(fn, tensors, names, kw, seed=n)
    want = _grads(lambda *a, **k: fn(*a, **k, backend="reference"), tensors, names, kw, seed=n)
    # dL/dm sums terms far larger than itself (its error is ~1e-9 of its size at every level, baseline included), so
    # every gradient is held to 1e-11 of the largest one.
    scale = max(float(g.abs().max()) for g in want.values())
    for name in names:
        err = float((got[name] - want[name]).abs().max())
        assert err <= 1e-11 * scale, f"grad_{name} n={n}: max abs error {err:.2e}, largest gradient {scale:.2e}"


def _corotated_block_cases(dim: int, dtype: torch.dtype) -> torch.Tensor:
    """19 deformation gradients (two full float32 blocks and a part-filled one; four full float64 blocks and a
    part-filled one) that mix, inside each block, the cases the polar decomposition branches on: the rest state,
    F = 0, rank one and two, an inversion, (nearly) repeated singular values, large stretches, a NaN, and random F."""
    from test_rotation import random_F, with_singular_values
    eye = torch.eye(dim, dtype=torch.float64)
    u = torch.tensor([0.6, 0.8, 0.0][:dim], dtype=torch.float64)
    special = [eye, torch.zeros(dim, dim, dtype=torch.float64), 0.7 * torch.outer(u, u.flip(0)),
               torch.diag(torch.tensor([1.0, -1.0, 1.0][:dim], dtype=torch.float64))  # inverted, |sigma| distinct
               @ with_singular_values((1.3, 1.0, 0.7)[:dim], 1, 2, D=dim)[0],
               torch.full((dim, dim), math.nan, dtype=torch.float64)]
    if dim == 3:
        special += [torch.diag(torch.tensor([1.2, 0.8, 0.0], dtype=torch.float64)),
                    with_singular_values((1.0, 1.0 + 1e-9, 2.0), 1, 1)[0],
                    with_singular_values((0.9, 0.9 + 1e-10, 0.9 - 1e-10), 1, 5)[0],
                    with_singular_values((40.0, 1.0, 0.02), 1, 7)[0]]
    rnd = random_F(40, 3, D=dim)
    F = torch.cat([torch.stack(special), rnd[: 19 - len(special)]])
    perm = torch.randperm(19, generator=torch.Generator().manual_seed(dim))  # the cases spread over the blocks
    return F[perm].to(dtype).contiguous()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("dim", [2, 3], ids=["2d", "3d"])
def test_corotated_stress_op_in_lanes_gives_each_particle_its_own_values(dim, dtype):
    """The stress op and its backward run a block all of fixed-corotated material in lanes, where the 3D polar
    decomposition's branches (Jacobi rotations, sort, rank-deficient F) are selects and its sweeps run while any lane
    needs one: each particle's stress and gradients are bit for bit those it gets alone (a block of one), whatever
    shares its block, a NaN included; and they agree with the twin where R is unique."""
    F = _corotated_block_cases(dim, dtype)
    n = F.shape[0]
    gen = torch.Generator().manual_seed(11)
    mu = (torch.rand(n, generator=gen, dtype=torch.float64) * 50 + 10).to(dtype)
    lam = (torch.rand(n, generator=gen, dtype=torch.float64) * 50 + 10).to(dtype)
    material = torch.zeros(n, dtype=torch.int32)
    G = torch.randn(n, dim, dim, generator=gen, dtype=torch.float64).to(dtype)

    def stress_and_grads(F, mu, lam, material, G, backend="compiled"):
        leaves = [t.clone().requires_grad_(True) for t in (F, mu, lam)]
        tau = mpmtorch.kirchhoff_stress(*leaves, material, backend=backend)
        return (tau.detach(), *torch.autograd.grad((tau * G).sum(), leaves))

    together = stress_and_grads(F, mu, lam, material, G)
    for p in range(n):
        alone = stress_and_grads(F[p:p + 1], mu[p:p + 1], lam[p:p + 1], material[p:p + 1], G[p:p + 1])
        for name, a, b in zip(("tau", "grad_F", "grad_mu", "grad_lam"), together, alone):
            assert torch.equal(a[p:p + 1], b) or (a[p].isnan().all() and b.isnan().all()), f"{name} of particle {p}"
    finite = torch.isfinite(F).flatten(1).all(1)
    F_twin = torch.where(finite[:, None, None], F.double(), torch.eye(dim, dtype=torch.float64))  # LAPACK refuses NaN
    regular = finite & (torch.linalg.matrix_rank(F_twin) == dim)
    want = stress_and_grads(F_twin, mu.double(), lam.double(), material, G.double(), backend="reference")
    scale = {name: float(w[regular].abs().max()) for name, w in zip(("tau", "F", "mu", "lam"), want)}
    tol = 1e-10 if dtype == torch.float64 else 2e-3
    for name, a, b in zip(scale, together, want):
        err = float((a.double() - b)[regular].abs().max())
        assert err <= tol * scale[name], f"{name}: max abs error {err:.2e} against the twin (largest {scale[name]:.2e})"
    # tau is unique even where R is not (R F^T is): F = 0 and rank-deficient F included.
    err = float((together[0].double() - want[0])[finite].abs().max())
    assert err <= tol * scale["tau"], f"tau of rank-deficient F: max abs error {err:.2e}"


# A subprocess's digests of substep and substep_elastic (forward and gradients), kirchhoff_stress (and its gradients)
# and p2g_mass on scenes whose particles sit on the stencils' edges, for each dim, order, dtype and thread count.
# MPMTORCH_SCALAR_BINS and MPMTORCH_LANE_GATHERS are read once per process.
_BINS_SCRIPT = r"""
import hashlib, json, sys
import torch
import mpmtorch
from mpmtorch.ops.extension import cpu_kernel_level
from mpmtorch.ops.stencil import margins

out = {"level": cpu_kernel_level()}
for dim in (2, 3):
    for order in (2, 3):
        for dtype in (torch.float32, torch.float64):
            for threads in (1, 2):
                torch.set_num_threads(threads)
                gen = torch.Generator().manual_seed(17)
                lo, hi = margins(order)
                res, dx, n = 12, 1.0 / 16.0, 203  # 203: full blocks of 8 and 4 lanes and a part-filled last one
                xi = lo + torch.rand(n, dim, generator=gen, dtype=torch.float64) * (res - hi - lo)
                # On the edges, exactly (dx a power of two): xi = lo, a base change (k + 1/2 quadratic, k + 1 cubic),
                # the largest xi whose stencil fits.
                xi[::7] = torch.floor(xi[::7] - lo) + lo
                xi[1::11] = lo
                xi[2::13] = res - hi - 2.0 ** -20
                x = (0.25 + xi * dx).to(dtype)
                f = dict(generator=gen, dtype=torch.float64)
                leaves = [x, (torch.randn(n, dim, **f) * 3.0).to(dtype), torch.randn(n, dim, dim, **f).to(dtype),
                          (torch.eye(dim, dtype=torch.float64) + 0.1 * torch.randn(n, dim, dim, **f)).to(dtype),
                          (torch.randn(n, dim, dim, **f) * 10.0).to(dtype), (torch.rand(n, **f) + 0.5).to(dtype),
                          torch.full((n,), dx ** dim / 4, dtype=dtype)]
                leaves = [t.clone().requires_grad_(True) for t in leaves]
                grid = dict(origin=[0.25] * dim, dx=dx, res=[res] * dim, order=order)
                step = mpmtorch.substep(*leaves, **grid, dt=1e-3, gravity=[0.0, -9.8, 0.0][:dim], drag=0.0,
                                        mass_threshold=1e-9, wall_kind=[2] * (2 * dim), wall_band=[2] * (2 * dim),
                                        clamp=True)
                loss = sum((o * torch.randn(o.shape, **f).to(dtype)).sum() for o in step)
                grads = torch.autograd.grad(loss, leaves)
                mass = mpmtorch.p2g_mass(leaves[0].detach(), leaves[5].detach(), **grid)
                # The built-in stress in the fused step and in its own op: all fixed-corotated blocks in lanes, blocks
                # with a neo-Hookean particle per particle.
                material = torch.zeros(n, dtype=torch.int32)
                material[100::9] = 1
                mu, lam = [(torch.rand(n, **f) * 20 + 5).to(dtype).requires_grad_(True) for _ in range(2)]
                elastic = [leaves[0], leaves[1], leaves[2], leaves[3], mu, lam, material, leaves[5], leaves[6]]
                step_e = mpmtorch.substep_elastic(*elastic, **grid, dt=1e-3, gravity=[0.0, -9.8, 0.0][:dim],
                                                  drag=0.0, mass_threshold=1e-9, wall_kind=[2] * (2 * dim),
                                                  wall_band=[2] * (2 * dim), clamp=True)
                loss_e = sum((o * torch.randn(o.shape, **f).to(dtype)).sum() for o in step_e)
                differentiable = [t for t in elastic if t.requires_grad]
                grads_e = torch.autograd.grad(loss_e, differentiable)
                tau = mpmtorch.kirchhoff_stress(leaves[3], mu, lam, material)
                grads_tau = torch.autograd.grad((tau * torch.randn(tau.shape, **f).to(dtype)).sum(),
                                                [leaves[3], mu, lam])
                digest = hashlib.sha256()
                for t in (*step, *grads, mass, *step_e, *grads_e, tau, *grads_tau):
                    digest.update(t.detach().contiguous().numpy().tobytes())
                out[f"{dim}d-order{order}-{str(dtype)[6:]}-{threads}t"] = digest.hexdigest()
print(json.dumps(out))
"""


@functools.lru_cache(maxsize=None)
def _lane_digests(switch: str | None) -> dict:
    """_BINS_SCRIPT's digests with the environment variable `switch` set to 1 (None: neither switch set)."""
    import json
    import os
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, MPMTORCH_MIN_PARTICLES_FOR_THREADS="0",
               PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    for name in ("MPMTORCH_SCALAR_BINS", "MPMTORCH_LANE_GATHERS"):
        env.pop(name, None)
    if switch is not None:
        env[switch] = "1"
    done = subprocess.run([sys.executable, "-c", _BINS_SCRIPT], env=env, capture_output=True, text=True, timeout=600,
                          cwd=root)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_lane_binning_gives_the_scalar_loops_schedule():
    """stencil_bins (csrc/cpu/stencils_cpu.h) bins full blocks of particles in lanes; MPMTORCH_SCALAR_BINS=1 sends
    every particle through its scalar loop. The bins fix the order of every node's sums and the node box which nodes
    are zeroed and updated, so equal bits from the two say both are the same: particles on the stencils' edges, 2D
    and 3D, both orders and dtypes, 1 and 2 threads, forward, gradients and p2g_mass."""
    lanes, scalar = _lane_digests(None), _lane_digests("MPMTORCH_SCALAR_BINS")
    if lanes["level"] == "baseline":
        pytest.skip("the baseline kernel level has no lanes: both runs take the scalar loop")
    assert lanes == scalar


def test_row_loads_give_the_gathers_bits():
    """The lane passes read a stencil row's grid values and a particle's row (x, v, C, F, tau) whole per lane and
    transpose them (load_lane_rows, csrc/cpu/lanes.h); MPMTORCH_LANE_GATHERS=1 sends those reads back to AVX2
    gathers. Both must read the same values into the same lanes, so every output and gradient has the same bits:
    the scenes of the binning test (particles on the stencils' edges, part-filled last blocks, 2D and 3D, both
    orders and dtypes, 1 and 2 threads), with a stress tensor and with the built-in stress in lanes and per
    particle."""
    loads, gathers = _lane_digests(None), _lane_digests("MPMTORCH_LANE_GATHERS")
    if loads["level"] != "avx2":
        pytest.skip(f"the row loads are the avx2 level's; this process runs the {loads['level']} kernels")
    assert loads == gathers
