"""The peer scene written with NVIDIA Warp, as a Warp user writes a differentiable simulation: one kernel per stage
(P2G with the stress, grid update, G2P), every step's particle state and grid in its own arrays (the tape replays
the adjoint kernels in reverse and needs every value it read), ``wp.Tape`` around the rollout and the loss, and
``tape.backward(loss)``. Warp's CPU device runs each launch on one thread, whatever ``threads`` says.

Kernels are built per scalar type (float32 or float64) by :func:`_kernels`; building and the first launch compile
them (LLVM), which the driver's warm-up call leaves out of the timings. :class:`WarpRunner` takes its array shapes
from the scene, so the 3D scene's runner (warp_peer3d.py) is this one with the 3D kernels. Nothing runs at import:
``import warp`` happens in :class:`WarpRunner`.
"""

# No "from __future__ import annotations": Warp reads the kernels' annotations as types, and closure types
# (vec2, mat22 of the chosen scalar) as strings would not resolve.
import functools
from typing import Any

import numpy as np

from .problem import PeerScene


def _import_warp():
    try:
        import warp as wp
    except ImportError as exc:
        raise ImportError("the Warp peer needs NVIDIA Warp: pip install 'mpmtorch[peers]' "
                          "(or pip install warp-lang==1.19.0)") from exc
    wp.config.log_level = wp.LOG_WARNING  # no init banner nor per-module load lines between the rows
    return wp


@functools.lru_cache(maxsize=None)
def _spline_weights(scalar_name: str):
    """weights(f) -> the quadratic B-spline weights of the three nodes on one axis, f = x / dx - base (a Warp
    function of one scalar type)."""
    wp = _import_warp()
    scalar = getattr(wp, scalar_name)
    vec3 = wp.types.vector(3, dtype=scalar)

    @wp.func
    def weights(f: scalar):
        a = scalar(1.5) - f
        b = f - scalar(1.0)
        c = f - scalar(0.5)
        return vec3(scalar(0.5) * a * a, scalar(0.75) - b * b, scalar(0.5) * c * c)

    return weights


@functools.lru_cache(maxsize=None)
def _add_control():
    """F0 = F_rest + U per particle: a kernel generic in the matrix type (Warp builds one per type at launch)."""
    wp = _import_warp()

    @wp.kernel(module="unique")
    def add_control(F_rest: wp.array(dtype=Any), U: wp.array(dtype=Any), F0: wp.array(dtype=Any)):
        p = wp.tid()
        F0[p] = F_rest[p] + U[p]

    return add_control


def _shared(scalar_name: str, dim: int):
    """What the 2D and 3D kernels share, for one scalar type and dimension: (wp, scalar, vec, mat, weights,
    add_control), vec and mat the dim-vector and dim x dim matrix types."""
    wp = _import_warp()
    scalar = getattr(wp, scalar_name)
    return (wp, scalar, wp.types.vector(dim, dtype=scalar), wp.types.matrix((dim, dim), dtype=scalar),
            _spline_weights(scalar_name), _add_control())


@functools.lru_cache(maxsize=None)
def _kernels(scalar_name: str):
    """The kernels of one scalar type ('float32' | 'float64'), built once per process."""
    wp, scalar, vec2, mat22, weights, add_control = _shared(scalar_name, 2)

    @wp.func
    def node_offset(i: int, j: int, fx: vec2, inv_dx: scalar):
        # x_i - x_p. A function, not inline: scalar(i) on an unrolled loop variable retypes the variable itself in
        # Warp 1.19, and the node index bx + i then fails to compile.
        return (vec2(scalar(i), scalar(j)) - fx) / inv_dx

    @wp.func
    def kirchhoff(F: mat22, mu: scalar, lam: scalar):
        # Fixed-corotated, closest rotation in closed form; lam (J - 1) cof(F) F^T = lam (J - 1) J I.
        a = F[0, 0] + F[1, 1]
        b = F[1, 0] - F[0, 1]
        r = wp.sqrt(a * a + b * b)
        c = a / r
        s = b / r
        R = mat22(c, -s, s, c)
        J = wp.determinant(F)
        return scalar(2.0) * mu * (F - R) * wp.transpose(F) + lam * (J - scalar(1.0)) * J * wp.identity(n=2, dtype=scalar)

    @wp.kernel(module="unique")
    def p2g(x: wp.array(dtype=vec2), v: wp.array(dtype=vec2), C: wp.array(dtype=mat22), F: wp.array(dtype=mat22),
            p_mass: scalar, p_vol: scalar, mu: scalar, lam: scalar, inv_dx: scalar, dt: scalar,
            grid_m: wp.array2d(dtype=scalar), grid_mv: wp.array2d(dtype=vec2)):
        p = wp.tid()
        xi = x[p] * inv_dx
        bx = int(wp.floor(xi[0] - scalar(0.5)))
        by = int(wp.floor(xi[1] - scalar(0.5)))
        fx = xi - vec2(scalar(bx), scalar(by))
        wx = weights(fx[0])
        wy = weights(fx[1])
        tau = kirchhoff(F[p], mu, lam)
        affine = p_mass * C[p] - (dt * p_vol * scalar(4.0) * inv_dx * inv_dx) * tau
        mv = p_mass * v[p]
        for i in range(3):
            for j in range(3):
                dpos = node_offset(i, j, fx, inv_dx)
                w = wx[i] * wy[j]
                wp.atomic_add(grid_m, bx + i, by + j, w * p_mass)
                wp.atomic_add(grid_mv, bx + i, by + j, w * (mv + affine * dpos))

    @wp.kernel(module="unique")
    def grid_update(grid_m: wp.array2d(dtype=scalar), grid_mv: wp.array2d(dtype=vec2), dt: scalar, gravity: vec2,
                    mass_threshold: scalar, band: int, res: int, grid_v: wp.array2d(dtype=vec2)):
        i, j = wp.tid()
        m = grid_m[i, j]
        u = vec2(scalar(0.0), scalar(0.0))
        if m > mass_threshold:
            u = grid_mv[i, j] / m + dt * gravity
            ux = u[0]
            uy = u[1]
            if i < band and ux < scalar(0.0):
                ux = scalar(0.0)
            if i >= res - band and ux > scalar(0.0):
                ux = scalar(0.0)
            if j < band and uy < scalar(0.0):
                uy = scalar(0.0)
            if j >= res - band and uy > scalar(0.0):
                uy = scalar(0.0)
            u = vec2(ux, uy)
        grid_v[i, j] = u

    @wp.kernel(module="unique")
    def g2p(x: wp.array(dtype=vec2), F: wp.array(dtype=mat22), grid_v: wp.array2d(dtype=vec2), inv_dx: scalar,
            dt: scalar, x_new: wp.array(dtype=vec2), v_new: wp.array(dtype=vec2), C_new: wp.array(dtype=mat22),
            F_new: wp.array(dtype=mat22)):
        p = wp.tid()
        xi = x[p] * inv_dx
        bx = int(wp.floor(xi[0] - scalar(0.5)))
        by = int(wp.floor(xi[1] - scalar(0.5)))
        fx = xi - vec2(scalar(bx), scalar(by))
        wx = weights(fx[0])
        wy = weights(fx[1])
        vp = vec2(scalar(0.0), scalar(0.0))
        Cp = mat22(scalar(0.0), scalar(0.0), scalar(0.0), scalar(0.0))
        for i in range(3):
            for j in range(3):
                dpos = node_offset(i, j, fx, inv_dx)
                w = wx[i] * wy[j]
                gv = grid_v[bx + i, by + j]
                vp = vp + w * gv
                Cp = Cp + (w * scalar(4.0) * inv_dx * inv_dx) * wp.outer(gv, dpos)
        v_new[p] = vp
        C_new[p] = Cp
        x_new[p] = x[p] + dt * vp
        F_new[p] = (wp.identity(n=2, dtype=scalar) + dt * Cp) * F[p]

    @wp.kernel(module="unique")
    def p2g_mass(x: wp.array(dtype=vec2), p_mass: scalar, inv_dx: scalar, grid_m: wp.array2d(dtype=scalar)):
        p = wp.tid()
        xi = x[p] * inv_dx
        bx = int(wp.floor(xi[0] - scalar(0.5)))
        by = int(wp.floor(xi[1] - scalar(0.5)))
        fx = xi - vec2(scalar(bx), scalar(by))
        wx = weights(fx[0])
        wy = weights(fx[1])
        for i in range(3):
            for j in range(3):
                wp.atomic_add(grid_m, bx + i, by + j, wx[i] * wy[j] * p_mass)

    @wp.kernel(module="unique")
    def grid_mass_loss(grid_m: wp.array2d(dtype=scalar), target: wp.array2d(dtype=scalar),
                       loss: wp.array(dtype=scalar)):
        i, j = wp.tid()
        d = grid_m[i, j] - target[i, j]
        wp.atomic_add(loss, 0, scalar(0.5) * d * d)

    return dict(wp=wp, scalar=scalar, vec=vec2, mat=mat22, add_control=add_control, p2g=p2g,
                grid_update=grid_update, g2p=g2p, p2g_mass=p2g_mass, grid_mass_loss=grid_mass_loss)


class WarpRunner:
    """The peer scene in Warp on the CPU device; ``forward()`` -> loss, ``forward_backward()`` -> (loss, dL/dU).

    The runner is written once for D = 2 and 3: the arrays take their shapes from the scene and their vector and
    matrix types from ``kernel_set`` (the 2D kernels here, the 3D ones in warp_peer3d.py)."""

    name = "warp"
    kernel_set = staticmethod(_kernels)

    def __init__(self, scene: PeerScene, dtype: str = "float32", threads: int = 1):
        k = self.kernel_set(dtype)
        wp = self.wp = k["wp"]
        wp.init()
        self.k, self.scene = k, scene
        self.threads = 1  # Warp's CPU launches are serial
        np_t = np.float64 if dtype == "float64" else np.float32
        self.np_t = np_t
        s, n, T, D = scene, scene.n, scene.steps, scene.dim
        nodes = (scene.res,) * D
        dev = self.device = "cpu"
        vec, mat, scalar = k["vec"], k["mat"], k["scalar"]

        def particles(dt_):
            return [wp.zeros(n, dtype=dt_, device=dev, requires_grad=True) for _ in range(T + 1)]

        self.x, self.v, self.C, self.F = particles(vec), particles(vec), particles(mat), particles(mat)
        self.x[0] = wp.array(s.x.astype(np_t), dtype=vec, device=dev, requires_grad=True)
        self.F_rest = wp.array(np.tile(np.eye(D, dtype=np_t), (n, 1, 1)), dtype=mat, device=dev)
        self.U = wp.array(s.U.astype(np_t), dtype=mat, device=dev, requires_grad=True)
        self.grid_m = [wp.zeros(nodes, dtype=scalar, device=dev, requires_grad=True) for _ in range(T)]
        self.grid_mv = [wp.zeros(nodes, dtype=vec, device=dev, requires_grad=True) for _ in range(T)]
        self.grid_v = [wp.zeros(nodes, dtype=vec, device=dev, requires_grad=True) for _ in range(T)]
        self.loss_grid = wp.zeros(nodes, dtype=scalar, device=dev, requires_grad=True)
        self.target = wp.array(s.target.astype(np_t), dtype=scalar, device=dev)
        self.loss = wp.zeros(1, dtype=scalar, device=dev, requires_grad=True)
        self.c = dict(p_mass=scalar(s.p_mass), p_vol=scalar(s.p_vol), mu=scalar(s.mu), lam=scalar(s.lam),
                      inv_dx=scalar(1.0 / s.dx), dt=scalar(s.dt), gravity=vec(*s.gravity),
                      threshold=scalar(s.mass_threshold))

    def _run(self) -> None:
        wp, k, c, s, dev = self.wp, self.k, self.c, self.scene, self.device
        n, res, nodes = s.n, s.res, (s.res,) * s.dim
        wp.launch(k["add_control"], dim=n, inputs=[self.F_rest, self.U, self.F[0]], device=dev)
        for t in range(s.steps):
            self.grid_m[t].zero_()
            self.grid_mv[t].zero_()
            wp.launch(k["p2g"], dim=n, device=dev,
                      inputs=[self.x[t], self.v[t], self.C[t], self.F[t], c["p_mass"], c["p_vol"], c["mu"],
                              c["lam"], c["inv_dx"], c["dt"], self.grid_m[t], self.grid_mv[t]])
            wp.launch(k["grid_update"], dim=nodes, device=dev,
                      inputs=[self.grid_m[t], self.grid_mv[t], c["dt"], c["gravity"], c["threshold"], s.wall_band,
                              res, self.grid_v[t]])
            wp.launch(k["g2p"], dim=n, device=dev,
                      inputs=[self.x[t], self.F[t], self.grid_v[t], c["inv_dx"], c["dt"], self.x[t + 1],
                              self.v[t + 1], self.C[t + 1], self.F[t + 1]])
        self.loss_grid.zero_()
        self.loss.zero_()
        wp.launch(k["p2g_mass"], dim=n, inputs=[self.x[s.steps], c["p_mass"], c["inv_dx"], self.loss_grid],
                  device=dev)
        wp.launch(k["grid_mass_loss"], dim=nodes, inputs=[self.loss_grid, self.target, self.loss], device=dev)

    def forward(self) -> float:
        self._run()
        return float(self.loss.numpy()[0])

    def forward_backward(self) -> tuple[float, np.ndarray]:
        tape = self.wp.Tape()
        with tape:
            self._run()
        tape.backward(loss=self.loss)
        grad = self.U.grad.numpy().astype(np.float64)
        tape.zero()
        return float(self.loss.numpy()[0]), grad

    def close(self) -> None:
        pass
