// MLS-MPM particle <-> grid transfers of one particle, each beside its vector-Jacobian product (VJP).
//
// Symbols (Hu et al. 2018): x_p position, v_p velocity, C_p APIC affine velocity, tau_p Kirchhoff stress,
// m_p mass, V_p volume; w_ip the B-spline weight of node i, dpos = x_i - x_p, D^-1 = kInertiaInv / dx^2.
// Stress is folded into the affine momentum:  A_p = m_p C_p - dt V_p D^-1 tau_p,
// and P2G scatters  m_i += w m_p,  (mv)_i += w (m_p v_p + A_p dpos).
// G2P gathers  v_p = sum_i w v_i,  C_p = D^-1 sum_i w v_i dpos^T.
//
// Scatters go through an `Add` functor (plain += on the CPU, where the caller schedules particles so that no two
// threads touch one node; atomicAdd on CUDA), so one source serves both backends.
#pragma once

#include "mpmtorch/bspline.h"

namespace mpmtorch {

template <typename T, int D, int Order>
MPM_HOST_DEVICE T inertia_inv(const GridSpec<T, D>& g) {
  return T(BSpline<Order>::kInertiaInv) * g.inv_dx * g.inv_dx;
}

// A_p = m C - dt V D^-1 tau.
template <typename T, int D>
MPM_HOST_DEVICE Mat<T, D> affine_momentum(T m, T vol, const Mat<T, D>& C, const Mat<T, D>& tau, T dt, T dinv) {
  Mat<T, D> A;
  const T s = dt * vol * dinv;
  for (int i = 0; i < D; ++i)
    for (int j = 0; j < D; ++j) A.m[i][j] = m * C.m[i][j] - s * tau.m[i][j];
  return A;
}

// b + M dpos, summed axis by axis in the stencil's loop order: ((b + M e_0 dpos_0) + M e_1 dpos_1) + ... The partial sum
// over the outer axes is the same for every node of a stencil row, so once the stencil loop is unrolled the compiler
// computes it once per row (matvec(M, dpos) + b, which starts each node from zero, cannot be shared).
template <typename T, int D>
MPM_HOST_DEVICE Vec<T, D> affine_at(const Vec<T, D>& b, const Mat<T, D>& M, const Vec<T, D>& dpos) {
  Vec<T, D> r = b;
  for (int k = 0; k < D; ++k)
    for (int a = 0; a < D; ++a) r[a] += M.m[a][k] * dpos[k];
  return r;
}

// Scatter one particle's mass and momentum. grid_mass: [nodes], grid_momentum: [nodes, D].
template <typename T, int D, int Order, typename Add>
MPM_HOST_DEVICE void p2g_particle(const Stencil<T, D, Order>& s, const GridSpec<T, D>& g, T m, const Vec<T, D>& v,
                                  const Mat<T, D>& A, T* grid_mass, T* grid_momentum, Add add) {
  Vec<T, D> mv;
  for (int a = 0; a < D; ++a) mv[a] = m * v[a];
  s.for_each_node(g, [&](int64_t node, T w, const Vec<T, D>& dpos) {
    add(grid_mass + node, w * m);
    const Vec<T, D> momentum = affine_at(mv, A, dpos);  // m v + A dpos
    for (int a = 0; a < D; ++a) add(grid_momentum + node * D + a, w * momentum[a]);
  });
}

// Mass-only scatter (used for the grid-mass loss and rendering).
template <typename T, int D, int Order, typename Add>
MPM_HOST_DEVICE void p2g_mass_particle(const Stencil<T, D, Order>& s, const GridSpec<T, D>& g, T m, T* grid_mass,
                                       Add add) {
  s.for_each_node(g, [&](int64_t node, T w, const Vec<T, D>&) { add(grid_mass + node, w * m); });
}

// VJP of p2g_particle, a pure gather. Given dL/dm_i and dL/d(mv)_i it returns, for this particle,
// dL/dx (weights and offsets both depend on x), dL/dv, dL/dA, dL/dm (through m v only; the m C part of A is
// added by the caller through dL/dA).
template <typename T, int D, int Order>
MPM_HOST_DEVICE void p2g_particle_vjp(const Stencil<T, D, Order>& s, const GridSpec<T, D>& g, T m,
                                      const Vec<T, D>& v, const Mat<T, D>& A, const T* grad_grid_mass,
                                      const T* grad_grid_momentum, Vec<T, D>& grad_x, Vec<T, D>& grad_v,
                                      Mat<T, D>& grad_A, T& grad_m) {
  grad_x = Vec<T, D>::zero();
  grad_v = Vec<T, D>::zero();
  grad_A = Mat<T, D>::zero();
  grad_m = T(0);
  Vec<T, D> sum_wgp = Vec<T, D>::zero();  // sum_i w gP_i
  Vec<T, D> mv;
  for (int a = 0; a < D; ++a) mv[a] = m * v[a];
  s.template for_each_node<true>(g, [&](int64_t node, T w, const Vec<T, D>& gw, const Vec<T, D>& dpos) {
    const T gm = grad_grid_mass[node];
    Vec<T, D> gp = Vec<T, D>::load(grad_grid_momentum + node * D);
    const Vec<T, D> momentum = affine_at(mv, A, dpos);  // m v + A dpos, as p2g_particle scattered it
    T gp_dot_contrib = T(0);
    for (int a = 0; a < D; ++a) gp_dot_contrib += gp[a] * momentum[a];
    // d/dx through the weight.
    const T through_w = gm * m + gp_dot_contrib;
    for (int a = 0; a < D; ++a) grad_x[a] += gw[a] * through_w;
    for (int a = 0; a < D; ++a) {
      sum_wgp[a] += w * gp[a];
      for (int b = 0; b < D; ++b) grad_A.m[a][b] += w * gp[a] * dpos[b];
    }
    grad_m += w * gm;
  });
  // dL/dm through m v: sum_i w gP_i . v, summed as v . sum_i w gP_i (one dot product, not one per node).
  for (int a = 0; a < D; ++a) grad_m += v[a] * sum_wgp[a];
  // d/dx through dpos = x_i - x_p: -A^T sum_i w gP_i.
  const Vec<T, D> At = matvec_t(A, sum_wgp);
  for (int a = 0; a < D; ++a) {
    grad_x[a] -= At[a];
    grad_v[a] = m * sum_wgp[a];
  }
}

// VJP of p2g_mass_particle: dL/dx and dL/dm.
template <typename T, int D, int Order>
MPM_HOST_DEVICE void p2g_mass_particle_vjp(const Stencil<T, D, Order>& s, const GridSpec<T, D>& g, T m,
                                           const T* grad_grid_mass, Vec<T, D>& grad_x, T& grad_m) {
  grad_x = Vec<T, D>::zero();
  grad_m = T(0);
  s.template for_each_node<true>(g, [&](int64_t node, T w, const Vec<T, D>& gw, const Vec<T, D>&) {
    const T gm = grad_grid_mass[node];
    for (int a = 0; a < D; ++a) grad_x[a] += gw[a] * gm * m;
    grad_m += w * gm;
  });
}

// G2P gather: v_p = sum w v_i, C_p = D^-1 sum w v_i dpos^T. grid_v: [nodes, D].
template <typename T, int D, int Order>
MPM_HOST_DEVICE void g2p_particle(const Stencil<T, D, Order>& s, const GridSpec<T, D>& g, T dinv,
                                  const T* grid_v, Vec<T, D>& v, Mat<T, D>& C) {
  v = Vec<T, D>::zero();
  C = Mat<T, D>::zero();
  s.for_each_node(g, [&](int64_t node, T w, const Vec<T, D>& dpos) {
    const Vec<T, D> vi = Vec<T, D>::load(grid_v + node * D);
    for (int a = 0; a < D; ++a) {
      v[a] += w * vi[a];
      for (int b = 0; b < D; ++b) C.m[a][b] += w * vi[a] * dpos[b];
    }
  });
  for (int a = 0; a < D; ++a)
    for (int b = 0; b < D; ++b) C.m[a][b] *= dinv;
}

// VJP of g2p_particle. Scatters dL/dv_i += w (gv + D^-1 gC dpos) through `add` and returns this particle's dL/dx:
// sum_i grad(w) (gv . v_i + D^-1 v_i^T gC dpos)  -  D^-1 gC^T sum_i w v_i.
// (The second term is linear in v_i: summing w v_i over the stencil first and applying gC^T once took a matrix-vector
// product out of the node loop, 9-27 per particle.)
template <typename T, int D, int Order, typename Add>
MPM_HOST_DEVICE void g2p_particle_vjp(const Stencil<T, D, Order>& s, const GridSpec<T, D>& g, T dinv,
                                      const T* grid_v, const Vec<T, D>& grad_v, const Mat<T, D>& grad_C,
                                      T* grad_grid_v, Vec<T, D>& grad_x, bool want_grid, bool want_x, Add add) {
  grad_x = Vec<T, D>::zero();
  Vec<T, D> sum_wv = Vec<T, D>::zero();
  Mat<T, D> grad_C_dinv;  // D^-1 gC
  for (int a = 0; a < D; ++a)
    for (int b = 0; b < D; ++b) grad_C_dinv.m[a][b] = dinv * grad_C.m[a][b];
  s.template for_each_node<true>(g, [&](int64_t node, T w, const Vec<T, D>& gw, const Vec<T, D>& dpos) {
    const Vec<T, D> h = affine_at(grad_v, grad_C_dinv, dpos);  // dL/dv_i per unit weight: gv + D^-1 gC dpos
    if (want_grid) {
      for (int a = 0; a < D; ++a) add(grad_grid_v + node * D + a, w * h[a]);
    }
    if (want_x) {
      const Vec<T, D> vi = Vec<T, D>::load(grid_v + node * D);
      T through_w = T(0);
      for (int a = 0; a < D; ++a) through_w += vi[a] * h[a];
      for (int a = 0; a < D; ++a) {
        grad_x[a] += gw[a] * through_w;
        sum_wv[a] += w * vi[a];
      }
    }
  });
  if (want_x) {
    const Vec<T, D> gCtv = matvec_t(grad_C_dinv, sum_wv);
    for (int a = 0; a < D; ++a) grad_x[a] -= gCtv[a];
  }
}

}  // namespace mpmtorch
