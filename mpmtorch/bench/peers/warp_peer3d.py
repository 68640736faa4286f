"""The 3D peer scene (the ball of mpmtorch.bench.peers.problem) written with NVIDIA Warp, the way the 2D one is
(warp_peer.py): one kernel per stage, per-step arrays, ``wp.Tape``; the runner is warp_peer.WarpRunner with these
kernels. The closest rotation is Warp's own ``wp.svd3``, R = U V^T: U and V come with det +1 and the smallest
singular value carries the sign of det F, so R is a rotation, as mpmtorch's. Its derivative is Warp's hand-written
adjoint (adj_svd3, the SVD's VJP with 1 / (sigma_j^2 - sigma_i^2) terms), exact where the singular values are
distinct, as they are here (the control makes F = diag(1.1, 0.9, 1)).

Nothing runs at import: ``import warp`` happens when a runner is built.
"""

# No "from __future__ import annotations": Warp reads the kernels' annotations as types (see warp_peer.py).
import functools

from .warp_peer import WarpRunner, _shared


@functools.lru_cache(maxsize=None)
def _kernels_3d(scalar_name: str):
    """The 3D kernels of one scalar type ('float32' | 'float64'), built once per process."""
    wp, scalar, vec3, mat33, weights, add_control = _shared(scalar_name, 3)

    @wp.func
    def stencil(xp: vec3, inv_dx: scalar):
        # The stencil's first node b = floor(x / dx - 1/2), fx = x / dx - b, and the weights along x, y and z.
        xi = xp * inv_dx
        b = wp.vec3i(int(wp.floor(xi[0] - scalar(0.5))), int(wp.floor(xi[1] - scalar(0.5))),
                     int(wp.floor(xi[2] - scalar(0.5))))
        fx = xi - vec3(scalar(b[0]), scalar(b[1]), scalar(b[2]))
        return b, fx, weights(fx[0]), weights(fx[1]), weights(fx[2])

    @wp.func
    def node_offset(i: int, j: int, k: int, fx: vec3, inv_dx: scalar):
        # x_i - x_p; a function for the reason given in warp_peer.py (scalar(i) on an unrolled loop variable).
        return (vec3(scalar(i), scalar(j), scalar(k)) - fx) / inv_dx

    @wp.func
    def kirchhoff(F: mat33, mu: scalar, lam: scalar):
        U, sigma, V = wp.svd3(F)
        R = U * wp.transpose(V)
        J = wp.determinant(F)
        return (scalar(2.0) * mu * (F - R) * wp.transpose(F)
                + lam * (J - scalar(1.0)) * J * wp.identity(n=3, dtype=scalar))

    @wp.func
    def slip(u: scalar, node: int, band: int, res: int):
        # A slip wall removes the velocity component into the wall on its band of nodes.
        if node < band and u < scalar(0.0):
            return scalar(0.0)
        if node >= res - band and u > scalar(0.0):
            return scalar(0.0)
        return u

    @wp.kernel(module="unique")
    def p2g(x: wp.array(dtype=vec3), v: wp.array(dtype=vec3), C: wp.array(dtype=mat33), F: wp.array(dtype=mat33),
            p_mass: scalar, p_vol: scalar, mu: scalar, lam: scalar, inv_dx: scalar, dt: scalar,
            grid_m: wp.array3d(dtype=scalar), grid_mv: wp.array3d(dtype=vec3)):
        p = wp.tid()
        b, fx, wx, wy, wz = stencil(x[p], inv_dx)
        tau = kirchhoff(F[p], mu, lam)
        affine = p_mass * C[p] - (dt * p_vol * scalar(4.0) * inv_dx * inv_dx) * tau
        mv = p_mass * v[p]
        for i in range(3):
            for j in range(3):
                for k in range(3):
                    dpos = node_offset(i, j, k, fx, inv_dx)
                    w = wx[i] * wy[j] * wz[k]
                    wp.atomic_add(grid_m, b[0] + i, b[1] + j, b[2] + k, w * p_mass)
                    wp.atomic_add(grid_mv, b[0] + i, b[1] + j, b[2] + k, w * (mv + affine * dpos))

    @wp.kernel(module="unique")
    def grid_update(grid_m: wp.array3d(dtype=scalar), grid_mv: wp.array3d(dtype=vec3), dt: scalar, gravity: vec3,
                    mass_threshold: scalar, band: int, res: int, grid_v: wp.array3d(dtype=vec3)):
        i, j, k = wp.tid()
        m = grid_m[i, j, k]
        u = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
        if m > mass_threshold:
            u = grid_mv[i, j, k] / m + dt * gravity
            u = vec3(slip(u[0], i, band, res), slip(u[1], j, band, res), slip(u[2], k, band, res))
        grid_v[i, j, k] = u

    @wp.kernel(module="unique")
    def g2p(x: wp.array(dtype=vec3), F: wp.array(dtype=mat33), grid_v: wp.array3d(dtype=vec3), inv_dx: scalar,
            dt: scalar, x_new: wp.array(dtype=vec3), v_new: wp.array(dtype=vec3), C_new: wp.array(dtype=mat33),
            F_new: wp.array(dtype=mat33)):
        p = wp.tid()
        b, fx, wx, wy, wz = stencil(x[p], inv_dx)
        vp = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
        Cp = mat33()
        for i in range(3):
            for j in range(3):
                for k in range(3):
                    dpos = node_offset(i, j, k, fx, inv_dx)
                    w = wx[i] * wy[j] * wz[k]
                    gv = grid_v[b[0] + i, b[1] + j, b[2] + k]
                    vp = vp + w * gv
                    Cp = Cp + (w * scalar(4.0) * inv_dx * inv_dx) * wp.outer(gv, dpos)
        v_new[p] = vp
        C_new[p] = Cp
        x_new[p] = x[p] + dt * vp
        F_new[p] = (wp.identity(n=3, dtype=scalar) + dt * Cp) * F[p]

    @wp.kernel(module="unique")
    def p2g_mass(x: wp.array(dtype=vec3), p_mass: scalar, inv_dx: scalar, grid_m: wp.array3d(dtype=scalar)):
        p = wp.tid()
        b, fx, wx, wy, wz = stencil(x[p], inv_dx)
        for i in range(3):
            for j in range(3):
                for k in range(3):
                    wp.atomic_add(grid_m, b[0] + i, b[1] + j, b[2] + k, wx[i] * wy[j] * wz[k] * p_mass)

    @wp.kernel(module="unique")
    def grid_mass_loss(grid_m: wp.array3d(dtype=scalar), target: wp.array3d(dtype=scalar),
                       loss: wp.array(dtype=scalar)):
        i, j, k = wp.tid()
        d = grid_m[i, j, k] - target[i, j, k]
        wp.atomic_add(loss, 0, scalar(0.5) * d * d)

    return dict(wp=wp, scalar=scalar, vec=vec3, mat=mat33, add_control=add_control, p2g=p2g,
                grid_update=grid_update, g2p=g2p, p2g_mass=p2g_mass, grid_mass_loss=grid_mass_loss)


class WarpRunner3D(WarpRunner):
    """The 3D peer scene in Warp on the CPU device (the 2D runner with the 3D kernels)."""

    kernel_set = staticmethod(_kernels_3d)
