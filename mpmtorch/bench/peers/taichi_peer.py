"""The peer scene, 2D or 3D, written with Taichi, as DiffTaichi's ``diffmpm.py`` writes it: per-step particle fields
``x[s, p]``, one grid that every substep clears, kernels clear_grid / p2g / grid_op / g2p, the substep's gradient
replaced (``ti.ad.grad_replaced`` / ``grad_for``) by one that recomputes the step's grid before running the grad
kernels in reverse, and ``ti.ad.Tape(loss)`` around the rollout and the loss. The kernels are written once for
D = 2 and 3, as Taichi's own ``mpm3d.py`` example writes its D-generic stencil (``ti.static(ti.grouped(ti.ndrange(
3, ..., 3)))``, unrolled); what differs by dimension is the closest rotation and where the stress is computed.

Closest rotation (det R = +1, as mpmtorch's):
  2D  in closed form. Not ti.polar_decompose: in Taichi 1.7.4 it returns a reflection where det F < 0, and its
      reverse-mode kernel reads unset variables.
  3D  not ti.polar_decompose either (diffmpm.py's choice): its 3D form (U V^T of ``ti.svd``, McAdams et al.'s Jacobi
      sweeps) has no reverse mode in Taichi 1.7.4; the gradient kernel stops with "[auto_diff.cpp:visit@1346] Not
      supported", for ``ti.svd`` alone too, in float32 and float64 (taichi-dev/taichi#7572, open). Instead the polar
      decomposition a Taichi user can differentiate: Newton's iteration R <- (R + R^-T) / 2 from R = F, a fixed
      NEWTON_POLAR_STEPS times, unrolled, so the reverse mode goes through every step. A step maps a singular value
      s to (s + 1/s) / 2 and its error e = s - 1 to about e^2 / 2, so 6 steps reach float64 rounding for every
      singular value in [0.5, 2] (the 3D scene's, measured at steps 50, 100, 150 and 200 on 32 to 64 cells: within
      [0.79, 1.26]). Where det F > 0, as here, the limit is mpmtorch's rotation; for det F < 0 it is a reflection.

In 3D, compile time, not run time, shapes two more choices (measured on this machine, float64, a cold offline cache):
  * the stencil loops stay unrolled: as runtime loops (``for i, j, k in ti.ndrange(3, 3, 3)``) inside the particle
    loop they compile in seconds, but Taichi 1.7.4's reverse mode then returns wrong gradients (relative L2 error ~1,
    where the unrolled loops match a numpy reference to 2e-16: statements beside an inner loop break what Taichi's
    autodiff documentation calls the kernel simplicity rule);
  * the stress has a kernel of its own, ``stress``, run before ``p2g`` in the substep and in its gradient, into a
    ``tau`` field whose gradient clear_grid clears every step: with the stress inside ``p2g``, as in 2D, ``p2g.grad``
    took 372 s to compile; split, the two take about 110 s, and a whole first 3D forward+backward about 3 minutes.
Taichi's offline cache (on by default; per grid size and scalar type, as the kernels capture the scene's sizes)
keeps the compiled kernels for later runs.

``ti.init`` (CPU arch, the scalar type, ``cpu_max_num_threads``) runs in :class:`TaichiRunner`, never at import; a
new runner re-initializes Taichi (the fields of an earlier runner are gone after that). The first call of every
kernel JIT-compiles it, which the driver's warm-up call leaves out of the timings.
"""

# No "from __future__ import annotations": Taichi reads kernel annotations (ti.i32) as objects.
import numpy as np

from .problem import PeerScene

# Newton steps of the 3D polar decomposition (module docstring): enough for singular values in [0.5, 2] in float64.
NEWTON_POLAR_STEPS = 6


def _import_taichi():
    try:
        import taichi as ti
    except ImportError as exc:
        raise ImportError("the Taichi peer needs Taichi: pip install 'mpmtorch[peers]' "
                          "(or pip install taichi==1.7.4)") from exc
    return ti


class TaichiRunner:
    """The peer scene (2D or 3D, from the scene) in Taichi on the CPU arch; ``forward()`` -> loss,
    ``forward_backward()`` -> (loss, dL/dU)."""

    name = "taichi"

    def __init__(self, scene: PeerScene, dtype: str = "float32", threads: int = 1):
        ti = self.ti = _import_taichi()
        real = ti.f64 if dtype == "float64" else ti.f32
        ti.init(arch=ti.cpu, default_fp=real, cpu_max_num_threads=int(threads), log_level=ti.WARN)
        self.scene, self.threads = scene, int(threads)
        self.np_t = np.float64 if dtype == "float64" else np.float32
        self._build(ti, real)

    def _build(self, ti, real) -> None:
        """The fields (D = 2 or 3, from the scene), the kernels of :meth:`_kernels` and the rollout over them; sets
        ``self._fields`` and ``self._rollout`` (the control, T substeps and the loss)."""
        s = self.scene
        D, n, T, nodes = s.dim, s.n, s.steps, (s.res,) * s.dim
        vec = lambda shape: ti.Vector.field(D, dtype=real, shape=shape, needs_grad=True)  # noqa: E731
        mat = lambda shape: ti.Matrix.field(D, D, dtype=real, shape=shape, needs_grad=True)  # noqa: E731
        f = dict(x=vec((T + 1, n)), v=vec((T + 1, n)), C=mat((T + 1, n)), F=mat((T + 1, n)), U=mat(n),
                 grid_m_in=ti.field(dtype=real, shape=nodes, needs_grad=True), grid_v_in=vec(nodes),
                 grid_v_out=vec(nodes), loss_grid=ti.field(dtype=real, shape=nodes, needs_grad=True),
                 target=ti.field(dtype=real, shape=nodes), loss=ti.field(dtype=real, shape=(), needs_grad=True))
        k = self._kernels(ti, real, f)
        clear_grid, p2g, grid_op, g2p = k["clear_grid"], k["p2g"], k["grid_op"], k["g2p"]
        # In 3D the stress has a kernel of its own, before P2G (the module docstring says why).
        stress = k.get("stress")

        @ti.ad.grad_replaced
        def substep(s):
            clear_grid()
            if stress is not None:
                stress(s)
            p2g(s)
            grid_op()
            g2p(s)

        @ti.ad.grad_for(substep)
        def substep_grad(s):
            clear_grid()
            if stress is not None:
                stress(s)
            p2g(s)
            grid_op()
            g2p.grad(s)
            grid_op.grad()
            p2g.grad(s)
            if stress is not None:
                stress.grad(s)

        def rollout():
            k["add_control"]()
            for s_ in range(T):
                substep(s_)
            k["p2g_mass"](T)
            k["grid_mass_loss"]()

        f["x"].from_numpy(np.broadcast_to(s.x.astype(self.np_t), (T + 1, n, D)).copy())
        f["U"].from_numpy(s.U.astype(self.np_t))
        f["target"].from_numpy(s.target.astype(self.np_t))
        self._fields = f
        self._rollout = rollout

    def _kernels(self, ti, real, fields: dict) -> dict:
        """The kernels over ``fields`` (:meth:`_build`) in the scene's dimension: clear_grid, add_control, stress
        (3D only), p2g, grid_op, g2p, p2g_mass, grid_mass_loss."""
        s = self.scene
        D, n, res = s.dim, s.n, s.res
        inv_dx, dx, dt = 1.0 / s.dx, s.dx, s.dt
        p_mass, p_vol, mu, lam = s.p_mass, s.p_vol, s.mu, s.lam
        gravity = ti.Vector(list(s.gravity))
        threshold, band = s.mass_threshold, s.wall_band
        stencil = (3,) * D  # nodes per axis of the quadratic B-spline's support
        x, v, C, F, U = (fields[name] for name in ("x", "v", "C", "F", "U"))
        grid_m_in, grid_v_in, grid_v_out = (fields[name] for name in ("grid_m_in", "grid_v_in", "grid_v_out"))
        loss_grid, target, loss = (fields[name] for name in ("loss_grid", "target", "loss"))
        tau = ti.Matrix.field(D, D, dtype=real, shape=n, needs_grad=True) if D == 3 else None  # the step's stress

        @ti.func
        def spline(xp):
            # The stencil's first node, x / dx - base, and the quadratic B-spline weights w[node, axis].
            base = ti.cast(xp * inv_dx - 0.5, ti.i32)
            fx = xp * inv_dx - ti.cast(base, real)
            return base, fx, ti.Matrix.rows([0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1) ** 2, 0.5 * (fx - 0.5) ** 2])

        @ti.func
        def node_weight(w, offset: ti.template()):
            # One product, no local stored twice (a local the reverse mode must stack costs compile time).
            if ti.static(D == 2):
                return w[offset[0], 0] * w[offset[1], 1]
            else:
                return w[offset[0], 0] * w[offset[1], 1] * w[offset[2], 2]

        @ti.func
        def closest_rotation_2d(Fp):
            a = Fp[0, 0] + Fp[1, 1]
            b = Fp[1, 0] - Fp[0, 1]
            norm = ti.sqrt(a * a + b * b)
            return ti.Matrix([[a / norm, -b / norm], [b / norm, a / norm]], dt=real)

        @ti.func
        def closest_rotation_3d(Fp):
            r = Fp
            for _ in ti.static(range(NEWTON_POLAR_STEPS)):
                r = 0.5 * (r + r.inverse().transpose())
            return r

        closest_rotation = closest_rotation_2d if D == 2 else closest_rotation_3d

        @ti.func
        def kirchhoff(Fp):
            r = closest_rotation(Fp)
            J = Fp.determinant()
            # lam (J - 1) cof(F) F^T = lam (J - 1) J I.
            return 2 * mu * (Fp - r) @ Fp.transpose() + ti.Matrix.diag(D, lam * (J - 1) * J)

        @ti.func
        def particle_stress(f, p):
            # 2D: in P2G itself; 3D: the stress kernel's, computed just before (the module docstring says why).
            if ti.static(D == 2):
                return kirchhoff(F[f, p])
            else:
                return tau[p]

        @ti.kernel
        def clear_grid():
            for I in ti.grouped(grid_m_in):
                grid_v_in[I] = ti.Vector.zero(real, D)
                grid_m_in[I] = 0
                grid_v_out[I] = ti.Vector.zero(real, D)
                grid_v_in.grad[I] = ti.Vector.zero(real, D)
                grid_m_in.grad[I] = 0
                grid_v_out.grad[I] = ti.Vector.zero(real, D)
            if ti.static(D == 3):
                for p in range(n):
                    tau.grad[p] = ti.Matrix.zero(real, D, D)

        @ti.kernel
        def add_control():
            for p in range(n):
                F[0, p] = ti.Matrix.identity(real, D) + U[p]

        @ti.kernel
        def stress(f: ti.i32):
            for p in range(n):
                tau[p] = kirchhoff(F[f, p])

        @ti.kernel
        def p2g(f: ti.i32):
            for p in range(n):
                base, fx, w = spline(x[f, p])
                affine = p_mass * C[f, p] - (dt * p_vol * 4 * inv_dx * inv_dx) * particle_stress(f, p)
                for offset in ti.static(ti.grouped(ti.ndrange(*stencil))):
                    dpos = (ti.cast(offset, real) - fx) * dx
                    weight = node_weight(w, offset)
                    grid_v_in[base + offset] += weight * (p_mass * v[f, p] + affine @ dpos)
                    grid_m_in[base + offset] += weight * p_mass

        @ti.kernel
        def grid_op():
            for I in ti.grouped(grid_m_in):
                m = grid_m_in[I]
                if m > threshold:
                    v_out = (1 / m) * grid_v_in[I] + dt * gravity
                    for d in ti.static(range(D)):
                        if I[d] < band and v_out[d] < 0:
                            v_out[d] = 0
                        if I[d] >= res - band and v_out[d] > 0:
                            v_out[d] = 0
                    grid_v_out[I] = v_out

        @ti.kernel
        def g2p(f: ti.i32):
            for p in range(n):
                base, fx, w = spline(x[f, p])
                new_v = ti.Vector.zero(real, D)
                new_C = ti.Matrix.zero(real, D, D)
                for offset in ti.static(ti.grouped(ti.ndrange(*stencil))):
                    dpos = (ti.cast(offset, real) - fx) * dx
                    g_v = grid_v_out[base + offset]
                    weight = node_weight(w, offset)
                    new_v += weight * g_v
                    new_C += (4 * inv_dx * inv_dx * weight) * g_v.outer_product(dpos)
                v[f + 1, p] = new_v
                C[f + 1, p] = new_C
                x[f + 1, p] = x[f, p] + dt * new_v
                F[f + 1, p] = (ti.Matrix.identity(real, D) + dt * new_C) @ F[f, p]

        @ti.kernel
        def p2g_mass(f: ti.i32):
            for p in range(n):
                base, _, w = spline(x[f, p])
                for offset in ti.static(ti.grouped(ti.ndrange(*stencil))):
                    loss_grid[base + offset] += node_weight(w, offset) * p_mass

        @ti.kernel
        def grid_mass_loss():
            for I in ti.grouped(loss_grid):
                d = loss_grid[I] - target[I]
                loss[None] += 0.5 * d * d

        kernels = dict(clear_grid=clear_grid, add_control=add_control, p2g=p2g, grid_op=grid_op, g2p=g2p,
                       p2g_mass=p2g_mass, grid_mass_loss=grid_mass_loss)
        if D == 3:
            kernels["stress"] = stress
        return kernels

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
