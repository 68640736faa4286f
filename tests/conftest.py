"""Shared test tables and particle-set builders.

One devices x dtypes table (STYLE rule 7): every op test is parametrized over ``DEVICES`` and ``DTYPES`` from here.
CUDA cases skip with a reason on a machine without a GPU, or when the extension was built without CUDA kernels.

Particle sets live on a grid ``Grid(origin, dx, res)``; positions are drawn in grid coordinates xi = (x - origin)/dx
inside the region where a particle's B-spline stencil fits the grid (``mpmtorch.ops.stencil.margins``):
quadratic 0.5 <= xi < res - 1.5, cubic 1 <= xi < res - 2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import pytest
import torch

import mpmtorch  # noqa: F401  (loads the extension, registers the ops)
from mpmtorch.ops.stencil import margins


def _cuda_skip_reason() -> str | None:
    if not torch.cuda.is_available():
        return "no CUDA device on this machine"
    if not torch._C._dispatch_has_kernel_for_dispatch_key("mpmtorch::p2g", "CUDA"):
        return "mpmtorch was built without CUDA kernels"
    return None


CUDA_SKIP_REASON = _cuda_skip_reason()

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(CUDA_SKIP_REASON is not None,
                                                                  reason=CUDA_SKIP_REASON or ""))]
DTYPES = [torch.float32, torch.float64]
ORDERS = [2, 3]

# Tolerances relative to the largest magnitude of the expected tensor. float64: the compiled kernels and the
# reference twin sum the same terms in different orders, so they agree to a few ulps of the largest term.
REL_TOL = {torch.float64: 1e-12, torch.float32: 2e-5}


@dataclass(frozen=True)
class Grid:
    origin: tuple[float, float]
    dx: float
    res: tuple[int, int]

    def valid_range(self, order: int) -> tuple[float, tuple[float, float]]:
        """(lo, (hi0, hi1)) of xi: a particle is inside iff lo <= xi_a < hi_a on every axis."""
        lo, hi = margins(order)
        return lo, (self.res[0] - hi, self.res[1] - hi)

    def to_world(self, xi: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(self.origin, dtype=xi.dtype, device=xi.device) + xi * self.dx


# A power-of-two dx with a dyadic origin makes x -> xi exact in both dtypes, so "exactly on a node/face/edge" is
# exactly that for the kernels and the reference alike. GRID_ODD exercises a non-dyadic dx and an odd res.
GRID_SMALL = Grid(origin=(-0.5, 0.25), dx=1.0 / 16.0, res=(12, 10))
GRID_ODD = Grid(origin=(0.1, -0.3), dx=0.07, res=(13, 11))


def device_or_skip(device: str) -> torch.device:
    if device == "cuda" and CUDA_SKIP_REASON is not None:
        pytest.skip(CUDA_SKIP_REASON)
    return torch.device(device)


def rel_err(actual: torch.Tensor, expected: torch.Tensor) -> float:
    scale = max(float(expected.detach().abs().max()) if expected.numel() else 0.0, 1e-300)
    return float((actual.detach() - expected.detach()).abs().max()) / scale if expected.numel() else 0.0


def assert_close(actual: torch.Tensor, expected: torch.Tensor, dtype: torch.dtype | None = None,
                 tol: float | None = None, what: str = "") -> None:
    """max |actual - expected| <= tol * max |expected| (tol from REL_TOL by dtype); exact zeros compare exactly."""
    assert actual.shape == expected.shape, f"{what}: shape {list(actual.shape)} != {list(expected.shape)}"
    assert actual.dtype == expected.dtype, f"{what}: dtype {actual.dtype} != {expected.dtype}"
    if expected.numel() == 0:
        return
    tol = REL_TOL[dtype or expected.dtype] if tol is None else tol
    scale = float(expected.detach().abs().max())
    err = float((actual.detach() - expected.detach()).abs().max())
    assert err <= tol * max(scale, 1e-30), f"{what}: max abs error {err:.3e} > {tol:.1e} * max |expected| {scale:.3e}"


# ------------------------------------------------------------------------------------------------ positions


def random_xi(n: int, grid: Grid, order: int, gen: torch.Generator, inset: float = 1e-3) -> torch.Tensor:
    """[n, 2] float64 grid coordinates uniform in the valid region, `inset` cells away from its edges."""
    lo, hi = grid.valid_range(order)
    u = torch.rand(n, 2, generator=gen, dtype=torch.float64)
    span = torch.tensor([hi[0] - lo - 2 * inset, hi[1] - lo - 2 * inset], dtype=torch.float64)
    return lo + inset + u * span


def lattice_xi(grid: Grid, order: int, offset: float, inset: float = 0.0) -> torch.Tensor:
    """All lattice points xi = k + offset (k integer) inside the valid region shrunk by `inset` cells: [M, 2]."""
    lo, hi = grid.valid_range(order)
    axes = []
    for a in range(2):
        k0 = math.ceil(lo + inset - offset)
        vals = [k + offset for k in range(k0, int(hi[a]) + 2) if lo + inset <= k + offset < hi[a] - inset]
        axes.append(torch.tensor(vals, dtype=torch.float64))
    g0, g1 = torch.meshgrid(axes[0], axes[1], indexing="ij")
    return torch.stack([g0.reshape(-1), g1.reshape(-1)], dim=1)


def node_xi(grid: Grid, order: int, inset: float = 0.0) -> torch.Tensor:
    """Particles exactly on grid nodes (integer xi). For the cubic spline these are where the base node changes."""
    return lattice_xi(grid, order, 0.0, inset)


def face_xi(grid: Grid, order: int, inset: float = 0.0) -> torch.Tensor:
    """Particles exactly on cell faces (half-integer xi). For the quadratic spline these are where the base changes."""
    return lattice_xi(grid, order, 0.5, inset)


def nudge_inside(x: torch.Tensor, grid: Grid, order: int) -> torch.Tensor:
    """Moves world positions `x` [M, 2] by as few ulps of their dtype as needed to lie inside the valid region under
    both xi formulas the ops use ((x - o)/dx in the reference, (x - o)*(1/dx) in the kernels). Points already inside
    are unchanged."""
    dtype = x.dtype
    lo, hi = grid.valid_range(order)
    origin = torch.tensor(grid.origin, dtype=dtype)
    hi_t = torch.tensor(hi, dtype=dtype)
    dx = torch.tensor(grid.dx, dtype=dtype)
    inv_dx = torch.tensor(1.0 / grid.dx, dtype=dtype)
    x = x.cpu()
    for _ in range(64):
        xi_div = (x - origin) / dx
        xi_mul = (x - origin) * inv_dx
        too_high = (xi_div >= hi_t) | (xi_mul >= hi_t)
        too_low = (xi_div < lo) | (xi_mul < lo)
        if not bool((too_high | too_low).any()):
            return x
        x = torch.where(too_high, torch.nextafter(x, torch.full_like(x, -math.inf)), x)
        x = torch.where(too_low, torch.nextafter(x, torch.full_like(x, math.inf)), x)
    raise AssertionError("nudge_inside: could not place the particles inside the valid region")  # pragma: no cover


def edge_x(grid: Grid, order: int, dtype: torch.dtype, device=None) -> torch.Tensor:
    """[9, 2] world positions in `dtype` as close to the edges of the valid region as the dtype allows: the low edge
    exactly (where representable), the largest representable position below the high edge, corners and edge
    midpoints."""
    lo, hi = grid.valid_range(order)
    cols = [[lo, hi[a], (lo + hi[a]) / 2] for a in range(2)]
    xi = torch.tensor([(p, q) for p in cols[0] for q in cols[1]], dtype=torch.float64)
    x = torch.tensor(grid.origin, dtype=dtype) + xi.to(dtype) * torch.tensor(grid.dx, dtype=dtype)
    return nudge_inside(x, grid, order).to(device)


def lattice_x(grid: Grid, order: int, dtype: torch.dtype, offset: float, inset: float = 0.0) -> torch.Tensor:
    """World positions in `dtype` of the lattice points xi = k + offset inside the valid region (nudged by an ulp
    where the low edge is not representable)."""
    return nudge_inside(grid.to_world(lattice_xi(grid, order, offset, inset)).to(dtype), grid, order)


def adversarial_x(grid: Grid, order: int, dtype: torch.dtype, device=None, with_edges: bool = True,
                  inset: float = 0.0) -> torch.Tensor:
    """Nodes, faces and (optionally) edge positions together: [M, 2] world positions in `dtype`."""
    parts = [lattice_x(grid, order, dtype, 0.0, inset), lattice_x(grid, order, dtype, 0.5, inset)]
    if with_edges:
        parts.append(edge_x(grid, order, dtype))
    return torch.cat(parts).to(device)


# ------------------------------------------------------------------------------------------------ particle sets


@dataclass
class ParticleSet:
    """Per-particle inputs of the ops. x [N, 2], v [N, 2], C [N, 2, 2], F [N, 2, 2], stress [N, 2, 2], mass [N],
    vol [N], mu [N], lam [N], material [N] int32."""

    x: torch.Tensor
    v: torch.Tensor
    C: torch.Tensor
    F: torch.Tensor
    stress: torch.Tensor
    mass: torch.Tensor
    vol: torch.Tensor
    mu: torch.Tensor
    lam: torch.Tensor
    material: torch.Tensor

    @property
    def n(self) -> int:
        return self.x.shape[0]


def make_particles(x: torch.Tensor | None = None, *, n: int | None = None, grid: Grid = GRID_SMALL, order: int = 2,
                   dtype: torch.dtype = torch.float64, device="cpu", seed: int = 0,
                   kind: str = "random") -> ParticleSet:
    """A random particle set. Positions: `x` if given, else `kind` in {"random", "nodes", "faces", "edges",
    "adversarial", "mixed"} ("mixed" = random plus all adversarial positions, in shuffled order)."""
    gen = torch.Generator().manual_seed(seed)
    if x is None:
        if kind == "random":
            x = grid.to_world(random_xi(n if n is not None else 64, grid, order, gen)).to(dtype)
        elif kind == "nodes":
            x = lattice_x(grid, order, dtype, 0.0)
        elif kind == "faces":
            x = lattice_x(grid, order, dtype, 0.5)
        elif kind == "edges":
            x = edge_x(grid, order, dtype)
        elif kind == "adversarial":
            x = adversarial_x(grid, order, dtype)
        elif kind == "mixed":
            x = torch.cat([grid.to_world(random_xi(n if n is not None else 64, grid, order, gen)).to(dtype),
                           adversarial_x(grid, order, dtype)])
            x = x[torch.randperm(x.shape[0], generator=gen)]
        else:
            raise ValueError(f"make_particles: unknown kind {kind!r}")
    x = x.to(dtype=dtype).contiguous()
    n = x.shape[0]

    def rnd(*shape, scale=1.0):
        return (scale * torch.randn(*shape, generator=gen, dtype=torch.float64)).to(dtype)

    eye = torch.eye(2, dtype=torch.float64)
    F = (eye + 0.2 * torch.randn(n, 2, 2, generator=gen, dtype=torch.float64)).to(dtype)
    ps = ParticleSet(
        x=x,
        v=rnd(n, 2),
        C=rnd(n, 2, 2, scale=3.0),
        F=F,
        stress=rnd(n, 2, 2, scale=10.0),
        mass=(0.5 + torch.rand(n, generator=gen, dtype=torch.float64)).to(dtype),
        vol=(0.5 + torch.rand(n, generator=gen, dtype=torch.float64)).to(dtype) * grid.dx ** 2,
        mu=(1.0 + torch.rand(n, generator=gen, dtype=torch.float64)).to(dtype),
        lam=(1.0 + torch.rand(n, generator=gen, dtype=torch.float64)).to(dtype),
        material=torch.randint(0, 3, (n,), generator=gen, dtype=torch.int32),
    )
    for name in ("x", "v", "C", "F", "stress", "mass", "vol", "mu", "lam", "material"):
        setattr(ps, name, getattr(ps, name).to(device).contiguous())
    return ps


def random_like(tensors: Sequence[torch.Tensor], seed: int = 1) -> list[torch.Tensor]:
    """Random cotangents shaped like `tensors` (for a random weighted sum of outputs)."""
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(t.shape, generator=gen, dtype=torch.float64).to(dtype=t.dtype, device=t.device)
            for t in tensors]


@pytest.fixture(params=DEVICES)
def device(request):
    return device_or_skip(request.param)


def _usable_cpus() -> int:
    """The CPUs this process may run on: its affinity mask, capped by a cgroup v2 CPU quota where one is set (a
    container's /proc/cpuinfo may list all of the host's cores)."""
    import os

    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    try:
        with open("/sys/fs/cgroup/cpu.max") as f:
            quota, period = f.read().split()[:2]
        if quota != "max":
            n = min(n, max(1, int(int(quota) // int(period))))
    except (OSError, ValueError):
        pass
    return max(1, n)


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_auto_num_workers(config):
    """`-n auto` (the README's test command): one worker per usable CPU, not per core psutil sees on the host."""
    return _usable_cpus()


@pytest.fixture(params=DTYPES, ids=["float32", "float64"])
def dtype(request):
    return request.param


@pytest.fixture(params=ORDERS, ids=["quadratic", "cubic"])
def order(request):
    return request.param


def load_script(name: str, register: bool = True):
    """scripts/<name>.py imported as a module named `name` (registered in sys.modules where `register`: dataclasses
    and pickling look their module up there), for the tests of the project's scripts."""
    import importlib.util
    import os
    import sys

    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scripts", f"{name}.py")
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    if register:
        sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def min_particles_for_threads() -> int:
    """kMinParticlesForThreads of csrc/cpu/parallel_cpu.h: CPU ops over fewer particles run on one thread, so a test
    of thread-count determinism needs more (or MPMTORCH_MIN_PARTICLES_FOR_THREADS=0 in a fresh process)."""
    import os
    import re

    header = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "csrc", "cpu", "parallel_cpu.h")
    with open(header) as f:
        found = re.search(r"constexpr int64_t kMinParticlesForThreads = (\d+);", f.read())
    assert found, f"{header} no longer defines kMinParticlesForThreads"
    return int(found.group(1))


@pytest.fixture
def restore_threads():
    """Restores torch's intra-op thread count after a test that changes it."""
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


# ------------------------------------------------------------------------------------------------ op schemas

# Names of each op's outputs, as its backward op names their cotangents (grad_<name>) and saved outputs (<name>).
OUTPUT_NAMES = {
    "p2g": ("grid_mass", "grid_momentum"),
    "g2p": ("v", "C"),
    "p2g_mass": ("grid_mass",),
    "kirchhoff_stress": ("tau",),
    "substep": ("x_new", "v_new", "C_new", "F_new"),
    "substep_elastic": ("x_new", "v_new", "C_new", "F_new"),
}


def schema_names(op: str) -> list[str]:
    """Argument names of torch.ops.mpmtorch.<op> (e.g. "p2g_backward"), in order."""
    return [a.name for a in getattr(torch.ops.mpmtorch, op).default._schema.arguments]


def forward_kwargs(op: str, args: Sequence) -> dict:
    """Positional arguments of the forward op -> keyword arguments by schema name."""
    names = schema_names(op)
    assert len(names) == len(args), f"{op}: schema has {len(names)} arguments, got {len(args)}"
    return dict(zip(names, args))


def backward_args(op: str, fwd: dict, cotangents: Sequence[torch.Tensor] | None = None) -> tuple:
    """Positional arguments of torch.ops.mpmtorch.<op>_backward, built from its schema so that a change of what the
    backward saves (forward outputs, extra state) needs no test change: grad_<output> from `cotangents` (zeros by
    default), forward inputs and forward outputs by name."""
    out = getattr(torch.ops.mpmtorch, op)(**fwd)
    out = out if isinstance(out, tuple) else (out,)
    outs = dict(zip(OUTPUT_NAMES[op], out))
    cots = dict(zip(OUTPUT_NAMES[op], cotangents if cotangents is not None else [torch.zeros_like(o) for o in out]))
    args = []
    for name in schema_names(f"{op}_backward"):
        if name in fwd:
            args.append(fwd[name])
        elif name.startswith("grad_") and name[5:] in cots:
            args.append(cots[name[5:]])
        elif name in outs:
            args.append(outs[name])
        else:
            raise KeyError(f"{op}_backward: no value for schema argument {name!r}")
    return tuple(args)


@pytest.fixture
def one_thread():
    """Run a test with one intra-op thread: the small inputs are overhead-bound, and on a shared 2-core machine two
    OpenMP threads mostly wait at barriers. Tests of parallelism (thread-count determinism) set the count themselves."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


ELASTIC_GRAD_NAMES = ("x", "v", "C", "F", "mu", "lam", "mass", "vol")


def check_elastic_op_against_twin(op, twin, tensors: dict, tail: tuple) -> None:
    """float64 gradcheck of a built-in-stress op (substep_elastic, rollout_elastic) w.r.t. its state and material
    inputs, then its outputs and its gradients for a random cotangent against its pure-torch twin. `tensors`: the op's
    tensor arguments by name, in order; `tail`: the scalar arguments after them."""
    leaves = [tensors[k].detach().clone().requires_grad_(True) for k in ELASTIC_GRAD_NAMES]

    def args(ts):
        kw = dict(zip(ELASTIC_GRAD_NAMES, ts))
        return (*(kw.get(k, tensors[k]) for k in tensors), *tail)

    # mass and vol (~1e-4) enter through factors near 1, so the finite-difference step is relative to their size.
    def scaled(*ts):
        return op(*args((*ts[:6], tensors["mass"] * ts[6], tensors["vol"] * ts[7])))

    ones = [torch.ones_like(tensors[k]).requires_grad_(True) for k in ("mass", "vol")]
    assert torch.autograd.gradcheck(scaled, (*leaves[:6], *ones), eps=1e-6, atol=1e-6, rtol=1e-5)
    out_c, out_r = op(*args(leaves)), twin(*args(leaves))
    for a, b in zip(out_c, out_r):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-13)
    cot = [torch.randn_like(o) for o in out_c]
    g_c = torch.autograd.grad(out_c, leaves, cot)
    g_r = torch.autograd.grad(out_r, leaves, cot)
    for name, a, b in zip(ELASTIC_GRAD_NAMES, g_c, g_r):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10, msg=name)


def assert_script_refuses(main, argv: list, capsys, sentence: str) -> None:
    """A script's main(argv) exits with argparse's usage error (code 2) and says `sentence` on stderr."""
    import pytest

    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    assert sentence in capsys.readouterr().err
