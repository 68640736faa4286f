"""The peer scene written with Taichi, as DiffTaichi's ``diffmpm.py`` writes it: per-step particle fields
``x[s, p]``, one grid that every substep clears, kernels clear_grid / p2g / grid_op / g2p, the substep's gradient
replaced (``ti.ad.grad_replaced`` / ``grad_for``) by one that recomputes the step's grid before running the grad
kernels in reverse, and ``ti.ad.Tape(loss)`` around the rollout and the loss.

``ti.init`` (CPU arch, the scalar type, ``cpu_max_num_threads``) runs in :class:`TaichiRunner`, never at import; a
new runner re-initializes Taichi (the fields of an earlier runner are gone after that). The first call of every
kernel JIT-compiles it, which the driver's warm-up call leaves out of the timings.
"""

# No "from __future__ import annotations": Taichi reads kernel annotations (ti.i32) as objects.
import numpy as np

from .problem import PeerScene


def _import_taichi():
    try:
        import taichi as ti
    except ImportError as exc:
        raise ImportError("the Taichi peer needs Taichi: pip install 'mpmtorch[peers]' "
                          "(or pip install taichi==1.7.4)") from exc
    return ti


class TaichiRunner:
    """The peer scene in Taichi on the CPU arch; ``forward()`` -> loss, ``forward_backward()`` -> (loss, dL/dU)."""

    name = "taichi"

    def __init__(self, scene: PeerScene, dtype: str = "float32", threads: int = 1):
        ti = self.ti = _import_taichi()
        real = ti.f64 if dtype == "float64" else ti.f32
        ti.init(arch=ti.cpu, default_fp=real, cpu_max_num_threads=int(threads), log_level=ti.WARN)
        self.scene, self.threads = scene, int(threads)
        self.np_t = np.float64 if dtype == "float64" else np.float32
        s = scene
        n, T, res = s.n, s.steps, s.res
        inv_dx, dx, dt = 1.0 / s.dx, s.dx, s.dt
        p_mass, p_vol, mu, lam = s.p_mass, s.p_vol, s.mu, s.lam
        gravity = ti.Vector(list(s.gravity))
        threshold, band = s.mass_threshold, s.wall_band

        vec = lambda shape: ti.Vector.field(2, dtype=real, shape=shape, needs_grad=True)  # noqa: E731
        mat = lambda shape: ti.Matrix.field(2, 2, dtype=real, shape=shape, needs_grad=True)  # noqa: E731
        x, v, C, F = vec((T + 1, n)), vec((T + 1, n)), mat((T + 1, n)), mat((T + 1, n))
        U = mat(n)
        grid_m_in = ti.field(dtype=real, shape=(res, res), needs_grad=True)
        grid_v_in, grid_v_out = vec((res, res)), vec((res, res))
        loss_grid = ti.field(dtype=real, shape=(res, res), needs_grad=True)
        target = ti.field(dtype=real, shape=(res, res))
        loss = ti.field(dtype=real, shape=(), needs_grad=True)

        @ti.kernel
        def clear_grid():
            for i, j in grid_m_in:
                grid_v_in[i, j] = [0, 0]
                grid_m_in[i, j] = 0
                grid_v_out[i, j] = [0, 0]
                grid_v_in.grad[i, j] = [0, 0]
                grid_m_in.grad[i, j] = 0
                grid_v_out.grad[i, j] = [0, 0]

        @ti.kernel
        def add_control():
            for p in range(n):
                F[0, p] = ti.Matrix.identity(real, 2) + U[p]

        @ti.kernel
        def p2g(f: ti.i32):
            for p in range(n):
                base = ti.cast(x[f, p] * inv_dx - 0.5, ti.i32)
                fx = x[f, p] * inv_dx - ti.cast(base, real)
                w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1) ** 2, 0.5 * (fx - 0.5) ** 2]
                Fp = F[f, p]
                # The closest rotation (det R = +1) in closed form, as mpmtorch's. Not ti.polar_decompose: in Taichi
                # 1.7.4 it returns a reflection where det F < 0, and its reverse-mode kernel reads unset variables.
                a = Fp[0, 0] + Fp[1, 1]
                b = Fp[1, 0] - Fp[0, 1]
                norm = ti.sqrt(a * a + b * b)
                r = ti.Matrix([[a / norm, -b / norm], [b / norm, a / norm]], dt=real)
                J = Fp.determinant()
                # Kirchhoff stress: lam (J - 1) cof(F) F^T = lam (J - 1) J I.
                tau = 2 * mu * (Fp - r) @ Fp.transpose() + ti.Matrix.diag(2, lam * (J - 1) * J)
                affine = p_mass * C[f, p] - (dt * p_vol * 4 * inv_dx * inv_dx) * tau
                for i in ti.static(range(3)):
                    for j in ti.static(range(3)):
                        offset = ti.Vector([i, j])
                        dpos = (ti.cast(offset, real) - fx) * dx
                        weight = w[i][0] * w[j][1]
                        grid_v_in[base + offset] += weight * (p_mass * v[f, p] + affine @ dpos)
                        grid_m_in[base + offset] += weight * p_mass

        @ti.kernel
        def grid_op():
            for i, j in grid_m_in:
                m = grid_m_in[i, j]
                if m > threshold:
                    v_out = (1 / m) * grid_v_in[i, j] + dt * gravity
                    if i < band and v_out[0] < 0:
                        v_out[0] = 0
                    if i >= res - band and v_out[0] > 0:
                        v_out[0] = 0
                    if j < band and v_out[1] < 0:
                        v_out[1] = 0
                    if j >= res - band and v_out[1] > 0:
                        v_out[1] = 0
                    grid_v_out[i, j] = v_out

        @ti.kernel
        def g2p(f: ti.i32):
            for p in range(n):
                base = ti.cast(x[f, p] * inv_dx - 0.5, ti.i32)
                fx = x[f, p] * inv_dx - ti.cast(base, real)
                w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
                new_v = ti.Vector.zero(real, 2)
                new_C = ti.Matrix.zero(real, 2, 2)
                for i in ti.static(range(3)):
                    for j in ti.static(range(3)):
                        offset = ti.Vector([i, j])
                        dpos = (ti.cast(offset, real) - fx) * dx
                        g_v = grid_v_out[base + offset]
                        weight = w[i][0] * w[j][1]
                        new_v += weight * g_v
                        new_C += (4 * inv_dx * inv_dx * weight) * g_v.outer_product(dpos)
                v[f + 1, p] = new_v
                C[f + 1, p] = new_C
                x[f + 1, p] = x[f, p] + dt * new_v
                F[f + 1, p] = (ti.Matrix.identity(real, 2) + dt * new_C) @ F[f, p]

        @ti.kernel
        def p2g_mass(f: ti.i32):
            for p in range(n):
                base = ti.cast(x[f, p] * inv_dx - 0.5, ti.i32)
                fx = x[f, p] * inv_dx - ti.cast(base, real)
                w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1) ** 2, 0.5 * (fx - 0.5) ** 2]
                for i in ti.static(range(3)):
                    for j in ti.static(range(3)):
                        loss_grid[base + ti.Vector([i, j])] += w[i][0] * w[j][1] * p_mass

        @ti.kernel
        def grid_mass_loss():
            for i, j in loss_grid:
                d = loss_grid[i, j] - target[i, j]
                loss[None] += 0.5 * d * d

        @ti.ad.grad_replaced
        def substep(s):
            clear_grid()
            p2g(s)
            grid_op()
            g2p(s)

        @ti.ad.grad_for(substep)
        def substep_grad(s):
            clear_grid()
            p2g(s)
            grid_op()
            g2p.grad(s)
            grid_op.grad()
            p2g.grad(s)

        def rollout():
            add_control()
            for s_ in range(T):
                substep(s_)
            p2g_mass(T)
            grid_mass_loss()

        x.from_numpy(np.broadcast_to(s.x.astype(self.np_t), (T + 1, n, 2)).copy())
        U.from_numpy(s.U.astype(self.np_t))
        target.from_numpy(s.target.astype(self.np_t))
        self._fields = dict(x=x, v=v, C=C, F=F, U=U, loss_grid=loss_grid, loss=loss)
        self._rollout = rollout

    def _reset(self) -> None:
        # v[0] and C[0] stay as created (zero: the body starts at rest); the rollout writes only steps 1..T.
        f = self._fields
        f["loss_grid"].fill(0)
        f["loss"][None] = 0

    def forward(self) -> float:
        self._reset()
        self._rollout()
        self.ti.sync()
        return float(self._fields["loss"][None])

    def forward_backward(self) -> tuple[float, np.ndarray]:
        self._reset()
        with self.ti.ad.Tape(loss=self._fields["loss"]):
            self._rollout()
        self.ti.sync()
        return float(self._fields["loss"][None]), self._fields["U"].grad.to_numpy().astype(np.float64)

    def close(self) -> None:
        self.ti.reset()
