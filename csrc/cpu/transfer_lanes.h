// The CPU substep's per-particle passes over blocks of particles in SIMD lanes (lanes.h): P2G with the affine momentum,
// the forward's last pass (G2P, advection, F update), and the backward's G2P VJP and P2G VJP. Per lane, the arithmetic
// of Stencil::build, p2g_particle, g2p_particle, advect_position, update_deformation and their VJPs
// (mpmtorch/bspline.h, transfer.h, advect.h), much of it by instantiating those templates for Lanes<T>. The grid reads
// take a stencil row's consecutive values whole per lane and transpose them (LaneStencil::load_nodes; AVX2), or are
// real AVX-512 gathers (vgatherdps), which GCC does not emit for the scalar loop vectorized by `omp simd` (README,
// Speed). The scatters (P2G, G2P VJP) compute a block's node contributions in lanes and add them to the grid
// one particle at a time, in the block's order, so each node receives its sums in the strip schedule's order as in
// the scalar loop. The scalar loops stay the path of the baseline level.
#pragma once

#include "lanes.h"

#if defined(MPMTORCH_CPU_LANES)

#include <algorithm>
#include <atomic>
#include <cstdint>

#include "cpu_backend.h"
#include "mpmtorch/advect.h"
#include "mpmtorch/bspline.h"
#include "mpmtorch/transfer.h"

namespace mpmtorch {

// Whether the int32 lane indices can address the particle arrays and the grid of this call.
template <typename T, int D>
bool lanes_fit(int64_t n, int64_t nodes) {
  return n * D * D < INT32_MAX && nodes * D < INT32_MAX;
}

// advect_position's clamp box for a block: per lane, axis 0's bounds are shifted to the particle's own tile (x, the
// step's input positions, picks it).
template <typename T, int D, int Order>
struct LaneClampBox {
  Lanes<T> lo[D], hi[D];
  LaneClampBox(const ClampBox<T, D, Order>& box, const Vec<Lanes<T>, D>& x) {
    using L = Lanes<T>;
    const L shift0 =
        box.tile_width > T(0) ? mpm_floor((x[0] - box.origin0) / box.tile_width) * box.tile_width : L(T(0));
    for (int c = 0; c < D; ++c) {
      lo[c] = c == 0 ? box.lo[0] + shift0 : L(box.lo[c]);
      hi[c] = c == 0 ? box.hi[0] + shift0 : L(box.hi[c]);
    }
  }
  // where x' lies outside the box (the clamp acts there)
  LaneMask<T> outside(const Lanes<T>& xn, int c) const { return (xn < lo[c]) | (xn > hi[c]); }
};

// A block's stencils (Stencil::build per lane, without its bounds test: stencil_bins checked every particle
// before the passes run).
template <typename T, int D, int Order>
struct LaneStencil {
  using L = Lanes<T>;
  using Index = LaneIndex<T>;
  static constexpr int W = BSpline<Order>::kWidth;
  Index first;  // flat index of the first node
  L f[D], w[D][W], dw[D][W], dpos_axis[D][W];

  LaneStencil(const Vec<L, D>& x, const GridSpec<T, D>& g) {
    first.i = typename Index::Reg{};
    for (int a = 0; a < D; ++a) {
      const L xi = (x[a] - g.origin[a]) * g.inv_dx;
      const L b = Order == 2 ? mpm_floor(xi - T(0.5)) : mpm_floor(xi) - T(1);  // BSpline<Order>::base
      f[a] = xi - b;
      BSpline<Order>::weights(f[a], w[a], dw[a]);
      for (int i = 0; i < W; ++i) dpos_axis[a][i] = (T(i) - f[a]) * g.dx;
      first = first * int32_t(g.res[a]) + whole_to_index(b);
    }
  }

  // The grid's C values at every stencil node, per lane: out[k][c] for the node k of for_each_node. A stencil row's
  // W nodes are W * C consecutive values, loaded whole per lane and transposed (load_lane_rows) where kLaneRows;
  // gathered otherwise. Either way the same values.
  template <int C, int K = IntPow<W, D>::value>
  void load_nodes(const GridSpec<T, D>& g, const T* grid, L (&out)[K][C]) const {
    if constexpr (kLaneRows<T>) {
      if (lane_gathers_forced()) return gather_nodes<C>(g, grid, out);
      constexpr int N = L::N;
      alignas(64) int32_t node0[N];
      for (int l = 0; l < N; ++l) node0[l] = first.i[l];
      MPM_UNROLL
      for (int r = 0; r < K / W; ++r) {
        const int64_t row = D == 2 ? int64_t(r) * g.res[1] : (int64_t(r / W) * g.res[1] + r % W) * g.res[2];
        const T* rows[N];
        for (int l = 0; l < N; ++l) rows[l] = grid + (node0[l] + row) * C;
        typename LaneRegs<T>::Value v[W * C];
        load_lane_rows<W * C>(rows, v);
        for (int j = 0; j < W; ++j)
          for (int c = 0; c < C; ++c) out[r * W + j][c] = L(v[j * C + c]);
      }
    } else {
      gather_nodes<C>(g, grid, out);
    }
  }
  template <int C, int K = IntPow<W, D>::value>
  void gather_nodes(const GridSpec<T, D>& g, const T* grid, L (&out)[K][C]) const {
    for_each_node(g, [&](int k, int32_t off, const L&, const Vec<L, D>&) {
      for (int c = 0; c < C; ++c) out[k][c] = L::gather(grid, (first + off) * C + c);
    });
  }

  // fn(k, offset, weight, dpos) for every stencil node in Stencil::for_each_node's order, or with WithGrad
  // fn(k, offset, weight, grad_weight, dpos): k counts the nodes, offset is the node's flat index minus `first` (the
  // same for every lane), grad_weight the weight's world-space gradient as Stencil::for_each_node<true> computes it.
  template <bool WithGrad = false, typename Fn>
  void for_each_node(const GridSpec<T, D>& g, Fn&& fn) const {
    Vec<L, D> dpos, gw;
    if constexpr (D == 2) {
      MPM_UNROLL
      for (int i = 0; i < W; ++i) {
        dpos[0] = dpos_axis[0][i];
        MPM_UNROLL
        for (int j = 0; j < W; ++j) {
          dpos[1] = dpos_axis[1][j];
          const int k = i * W + j;
          const int32_t offset = int32_t(i * g.res[1] + j);
          if constexpr (WithGrad) {
            gw[0] = dw[0][i] * g.inv_dx * w[1][j];
            gw[1] = dw[1][j] * g.inv_dx * w[0][i];
            fn(k, offset, w[0][i] * w[1][j], gw, dpos);
          } else {
            fn(k, offset, w[0][i] * w[1][j], dpos);
          }
        }
      }
    } else {
      MPM_UNROLL
      for (int i = 0; i < W; ++i) {
        dpos[0] = dpos_axis[0][i];
        MPM_UNROLL
        for (int j = 0; j < W; ++j) {
          dpos[1] = dpos_axis[1][j];
          const L wij = w[0][i] * w[1][j];
          MPM_UNROLL
          for (int k = 0; k < W; ++k) {
            dpos[2] = dpos_axis[2][k];
            const int node = (i * W + j) * W + k;
            const int32_t offset = int32_t((i * g.res[1] + j) * g.res[2] + k);
            if constexpr (WithGrad) {
              gw[0] = dw[0][i] * g.inv_dx * w[1][j] * w[2][k];
              gw[1] = dw[1][j] * g.inv_dx * w[0][i] * w[2][k];
              gw[2] = dw[2][k] * g.inv_dx * w[0][i] * w[1][j];
              fn(node, offset, wij * w[2][k], gw, dpos);
            } else {
              fn(node, offset, wij * w[2][k], dpos);
            }
          }
        }
      }
    }
  }
};

// Adds a block's node contributions to a grid of C values per node: contrib[k][c][l] to grid[(first[l] + offset[k]) * C
// + c], for the lanes l < count one after another and each lane's nodes in order, so every node receives its sums in
// the order of the scalar loop (lanes are the particles in the strip schedule's order). A stencil row's W nodes are
// consecutive in the grid, so only the row starts are read from offset; within a row the addresses are constants.
template <int W, typename T, int K, int C, int N>
void scatter_lanes(T* grid, const int32_t (&first)[N], const int32_t (&offset)[K], const T (&contrib)[K][C][N],
                   int count) {
  constexpr int R = K / W;  // stencil rows
  int64_t row[R];
  for (int r = 0; r < R; ++r) row[r] = int64_t(offset[r * W]) * C;
  for (int l = 0; l < count; ++l) {
    T* const base = grid + int64_t(first[l]) * C;
#pragma GCC unroll 16
    for (int r = 0; r < R; ++r) {
      T* const at = base + row[r];
      MPM_UNROLL
      for (int j = 0; j < W; ++j)
        for (int c = 0; c < C; ++c) at[j * C + c] += contrib[r * W + j][c][l];
    }
  }
}

// ------------------------------------------------------------------------------------------------------------ P2G

// Where P2G reads: the particle arrays ([n, ...], indexed through the block's particle list).
template <typename T, int D>
struct P2GLaneArgs {
  const T* x;
  const T* v;
  const T* C;
  const T* m;
  const T* vol;
};

// Scatters the `count` (1..N) particles ps[0..count) into grid_mass [nodes] and grid_mom [nodes, D], in that order.
// Their Kirchhoff stress is stress_of(particle, ps, count), a Mat<Lanes<T>, D> (`particle`: ps as lane indices, the
// lanes past count repeating the last one).
template <typename T, int D, int Order, typename StressOf>
void p2g_block(const int64_t* ps, int count, const P2GLaneArgs<T, D>& a, const StressOf& stress_of,
               const GridSpec<T, D>& g, T dt, T dinv, T* grid_mass, T* grid_mom) {
  using L = Lanes<T>;
  using Index = LaneIndex<T>;
  constexpr int N = L::N;
  constexpr int K = IntPow<BSpline<Order>::kWidth, D>::value;  // nodes per stencil
  const Index particle = Index::of(ps, count);
  const Vec<L, D> xp = gather_vec<D>(a.x, particle), vp = gather_vec<D>(a.v, particle);
  const Mat<L, D> Cp = gather_mat<D>(a.C, particle);
  const Mat<L, D> taup = stress_of(particle, ps, count);
  Vec<L, D> mv;
  const L m = L::gather(a.m, particle);
  const Mat<L, D> A = affine_momentum(m, L::gather(a.vol, particle), Cp, taup, L(dt), L(dinv));
  for (int c = 0; c < D; ++c) mv[c] = m * vp[c];

  const LaneStencil<T, D, Order> st(xp, g);
  alignas(64) T mass[K][1][N];  // per node: w m
  alignas(64) T mom[K][D][N];   // w (m v + A dpos)
  int32_t offset[K];
  st.for_each_node(g, [&](int k, int32_t off, const L& weight, const Vec<L, D>& dpos) {
    offset[k] = off;
    (weight * m).store(mass[k][0]);
    const Vec<L, D> momentum = affine_at(mv, A, dpos);
    for (int c = 0; c < D; ++c) (weight * momentum[c]).store(mom[k][c]);
  });
  alignas(64) int32_t first[N];
  for (int l = 0; l < N; ++l) first[l] = st.first.i[l];
  scatter_lanes<BSpline<Order>::kWidth>(grid_mass, first, offset, mass, count);
  scatter_lanes<BSpline<Order>::kWidth>(grid_mom, first, offset, mom, count);
}

// -------------------------------------------------------------------------------------------------------- G2P VJP

// The backward's G2P VJP pass (strip order: it scatters dL/dv_i). Reads the step's x [n, D] and F [n, D, D], the
// forward's v' and C', the incoming dL/dx', dL/dv', dL/dC', dL/dF' and the recomputed grid_v [nodes, D]; adds to
// grad_grid_v [nodes, D] and writes dL/dx (through x' and the G2P weights) and dL/dF (through F').
template <typename T, int D>
struct G2PVjpLaneArgs {
  const T* x;
  const T* F;
  const T* v_new;
  const T* C_new;
  const T* grad_x_new;
  const T* grad_v_new;
  const T* grad_C_new;
  const T* grad_F_new;
  const T* grid_v;
  T* grad_grid_v;
  T* grad_x;
  T* grad_F;
};

// The `count` (1..N) particles ps[0..count), as the scalar pass computes them (advect_position's clamp test,
// update_deformation_vjp, g2p_particle_vjp).
template <typename T, int D, int Order>
void g2p_vjp_block(const int64_t* ps, int count, const G2PVjpLaneArgs<T, D>& a, const GridSpec<T, D>& g, T dinv,
                   T dt, bool clamp, const ClampBox<T, D, Order>& box) {
  using L = Lanes<T>;
  using Index = LaneIndex<T>;
  constexpr int N = L::N;
  constexpr int K = IntPow<BSpline<Order>::kWidth, D>::value;
  const Index particle = Index::of(ps, count);
  const Vec<L, D> xp = gather_vec<D>(a.x, particle), vp = gather_vec<D>(a.v_new, particle);
  const Mat<L, D> Cp = gather_mat<D>(a.C_new, particle), Fp = gather_mat<D>(a.F, particle);
  const Mat<L, D> gFn = gather_mat<D>(a.grad_F_new, particle);
  Mat<L, D> gCp = gather_mat<D>(a.grad_C_new, particle);
  // dL/dx' reaches x and v' only where the clamp of advect_position was not active.
  Vec<L, D> gx_dir = gather_vec<D>(a.grad_x_new, particle), gvp = gather_vec<D>(a.grad_v_new, particle);
  if (clamp) {
    const LaneClampBox<T, D, Order> lanes_box(box, xp);
    for (int c = 0; c < D; ++c) gx_dir[c] = mpm_select(lanes_box.outside(xp[c] + dt * vp[c], c), L(T(0)), gx_dir[c]);
  }
  for (int c = 0; c < D; ++c) gvp[c] += dt * gx_dir[c];
  Mat<L, D> grad_F;
  update_deformation_vjp(Fp, Cp, L(dt), gFn, gCp, grad_F);

  // g2p_particle_vjp
  const LaneStencil<T, D, Order> st(xp, g);
  Mat<L, D> grad_C_dinv;  // D^-1 gC
  for (int c = 0; c < D; ++c)
    for (int d = 0; d < D; ++d) grad_C_dinv.m[c][d] = dinv * gCp.m[c][d];
  Vec<L, D> grad_x = Vec<L, D>::zero(), sum_wv = Vec<L, D>::zero();
  alignas(64) T grad_grid[K][D][N];  // per node: w (gv + D^-1 gC dpos)
  int32_t offset[K];
  L grid_v[K][D];
  st.template load_nodes<D>(g, a.grid_v, grid_v);
  st.template for_each_node<true>(
      g, [&](int k, int32_t off, const L& w, const Vec<L, D>& gw, const Vec<L, D>& dpos) {
        offset[k] = off;
        const Vec<L, D> h = affine_at(gvp, grad_C_dinv, dpos);
        for (int c = 0; c < D; ++c) (w * h[c]).store(grad_grid[k][c]);
        Vec<L, D> vi;
        for (int c = 0; c < D; ++c) vi[c] = grid_v[k][c];
        L through_w = L(T(0));
        for (int c = 0; c < D; ++c) through_w += vi[c] * h[c];
        for (int c = 0; c < D; ++c) grad_x[c] += gw[c] * through_w;
      });
  // sum w v_i in a pass of its own, for registers as in p2g_vjp_block.
  st.for_each_node(g, [&](int k, int32_t, const L& w, const Vec<L, D>&) {
    for (int c = 0; c < D; ++c) sum_wv[c] += w * grid_v[k][c];
  });
  const Vec<L, D> gCtv = matvec_t(grad_C_dinv, sum_wv);
  for (int c = 0; c < D; ++c) grad_x[c] = gx_dir[c] + (grad_x[c] - gCtv[c]);

  alignas(64) int32_t first[N];
  for (int l = 0; l < N; ++l) first[l] = st.first.i[l];
  scatter_lanes<BSpline<Order>::kWidth>(a.grad_grid_v, first, offset, grad_grid, count);
  alignas(64) T out[D + D * D][N];
  for (int c = 0; c < D; ++c) {
    grad_x[c].store(out[c]);
    for (int d = 0; d < D; ++d) grad_F.m[c][d].store(out[D + c * D + d]);
  }
  for (int l = 0; l < count; ++l) {
    const int64_t p = ps[l];
    for (int c = 0; c < D; ++c) a.grad_x[p * D + c] = out[c][l];
    for (int e = 0; e < D * D; ++e) a.grad_F[p * D * D + e] = out[D + e][l];
  }
}

// -------------------------------------------------------------------------------------------------------- P2G VJP

// The backward's P2G VJP pass (a pure gather, particles in index order): reads the step's inputs ([n, ...]), its stress
// `tau` [n, D, D] (the stress tensor, or the built-in stress the recomputed P2G kept) and the grid's dL/dm_i [nodes],
// dL/d(mv)_i [nodes, D]; adds dL/dx to grad_x and writes dL/dv, dL/dC, dL/dm, dL/dV.
template <typename T, int D>
struct P2GVjpLaneArgs {
  int64_t n;
  const T* x;
  const T* v;
  const T* C;
  const T* m;
  const T* vol;
  const T* tau;
  const T* grad_grid_mass;
  const T* grad_grid_mom;
  T* grad_x;
  T* grad_v;
  T* grad_C;
  T* grad_m;
  T* grad_vol;
};

// Particles block * N .. block * N + N - 1, as the scalar pass computes them (p2g_particle_vjp and the chain through
// A = m C - dt V D^-1 tau); their dL/dtau goes to on_grad_tau(particle, p0, valid, grad_tau) (lane l: particle
// p0 + l, for l < valid), after the other gradients are written.
template <typename T, int D, int Order, typename OnGradTau>
void p2g_vjp_block(int64_t block, const P2GVjpLaneArgs<T, D>& a, const GridSpec<T, D>& g, T dt, T dinv,
                   const OnGradTau& on_grad_tau) {
  using L = Lanes<T>;
  using Index = LaneIndex<T>;
  constexpr int N = L::N;
  const int64_t p0 = block * N;
  const int valid = int(std::min<int64_t>(N, a.n - p0));
  const Index particle = Index::iota(p0, a.n - 1);

  const Vec<L, D> xp = gather_vec<D>(a.x, particle), vp = gather_vec<D>(a.v, particle);
  const Mat<L, D> Cp = gather_mat<D>(a.C, particle), taup = gather_mat<D>(a.tau, particle);
  Vec<L, D> mv;
  const L m = L::gather(a.m, particle);
  const L vol = L::gather(a.vol, particle);
  const Mat<L, D> A = affine_momentum(m, vol, Cp, taup, L(dt), L(dinv));
  for (int c = 0; c < D; ++c) mv[c] = m * vp[c];

  // p2g_particle_vjp
  const LaneStencil<T, D, Order> st(xp, g);
  Vec<L, D> grad_x = Vec<L, D>::zero(), sum_wgp = Vec<L, D>::zero();
  Mat<L, D> grad_A = Mat<L, D>::zero();
  L grad_m = L(T(0));
  constexpr int K = IntPow<BSpline<Order>::kWidth, D>::value;
  L grad_grid_mass[K][1], grad_grid_mom[K][D];
  st.template load_nodes<1>(g, a.grad_grid_mass, grad_grid_mass);
  st.template load_nodes<D>(g, a.grad_grid_mom, grad_grid_mom);
  // Two passes over the nodes, each accumulator's sum in the scalar loop's order: dL/dx through the weights (it
  // needs A and m v live), then the sums the weights multiply (sum w gP, dL/dA, dL/dm). In one pass their 16
  // accumulators and A did not fit AVX2's 16 registers, and the spills cost more than computing the weights twice
  // (README Speed, "The node sums in two passes"; three passes, one a row of dL/dA each, were slower).
  st.template for_each_node<true>(
      g, [&](int k, int32_t, const L&, const Vec<L, D>& gw, const Vec<L, D>& dpos) {
        const L gm = grad_grid_mass[k][0];
        Vec<L, D> gp;
        for (int c = 0; c < D; ++c) gp[c] = grad_grid_mom[k][c];
        const Vec<L, D> momentum = affine_at(mv, A, dpos);
        L gp_dot_contrib = L(T(0));
        for (int c = 0; c < D; ++c) gp_dot_contrib += gp[c] * momentum[c];
        const L through_w = gm * m + gp_dot_contrib;
        for (int c = 0; c < D; ++c) grad_x[c] += gw[c] * through_w;
      });
  st.for_each_node(g, [&](int k, int32_t, const L& w, const Vec<L, D>& dpos) {
    const L gm = grad_grid_mass[k][0];
    Vec<L, D> gp;
    for (int c = 0; c < D; ++c) gp[c] = grad_grid_mom[k][c];
    for (int c = 0; c < D; ++c) {
      sum_wgp[c] += w * gp[c];
      for (int d = 0; d < D; ++d) grad_A.m[c][d] += w * gp[c] * dpos[d];
    }
    grad_m += w * gm;
  });
  for (int c = 0; c < D; ++c) grad_m += vp[c] * sum_wgp[c];
  const Vec<L, D> At = matvec_t(A, sum_wgp);
  Vec<L, D> grad_v;
  for (int c = 0; c < D; ++c) {
    grad_x[c] -= At[c];
    grad_v[c] = m * sum_wgp[c];
  }

  // the chain through A
  const L s_tau = -dt * vol * dinv;
  Mat<L, D> grad_C, grad_tau;
  for (int c = 0; c < D; ++c)
    for (int d = 0; d < D; ++d) {
      grad_C.m[c][d] = m * grad_A.m[c][d];
      grad_tau.m[c][d] = s_tau * grad_A.m[c][d];
    }
  const L grad_mass = grad_m + frobenius_dot(grad_A, Cp);
  const L grad_vol = -dt * dinv * frobenius_dot(grad_A, taup);

  // Lanes to the outputs, one particle at a time (see g2p_advect_block).
  constexpr int Outs = 2 * D + D * D + 2;
  alignas(64) T out[Outs][N];
  for (int c = 0; c < D; ++c) {
    grad_x[c].store(out[c]);
    grad_v[c].store(out[D + c]);
    for (int d = 0; d < D; ++d) grad_C.m[c][d].store(out[2 * D + c * D + d]);
  }
  grad_mass.store(out[Outs - 2]);
  grad_vol.store(out[Outs - 1]);
  for (int l = 0; l < valid; ++l) {
    const int64_t p = p0 + l;
    for (int c = 0; c < D; ++c) {
      a.grad_x[p * D + c] += out[c][l];
      a.grad_v[p * D + c] = out[D + c][l];
    }
    for (int e = 0; e < D * D; ++e) a.grad_C[p * D * D + e] = out[2 * D + e][l];
    a.grad_m[p] = out[Outs - 2][l];
    a.grad_vol[p] = out[Outs - 1][l];
  }
  on_grad_tau(particle, p0, valid, grad_tau);
}

// Lane l of a block's matrices, for the scalar code a block falls back to.
template <typename T, int D>
Mat<T, D> lane_of(const Mat<Lanes<T>, D>& A, int l) {
  Mat<T, D> r;
  for (int c = 0; c < D; ++c)
    for (int d = 0; d < D; ++d) r.m[c][d] = A.m[c][d].v[l];
  return r;
}

// ------------------------------------------------------------------------------------------ G2P, advect, F update

// Where the forward's last pass reads and writes: particle arrays are [n, D] / [n, D, D], grid_v is [nodes, D].
template <typename T, int D>
struct G2PLaneArgs {
  int64_t n;
  const T* x;
  const T* F;
  const T* grid_v;
  T* x_new;
  T* v_new;
  T* C_new;
  T* F_new;
};

// Particles block * N .. block * N + N - 1 (lanes past n repeat particle n - 1 and are not stored). A particle whose
// v', C' or F' is not finite is recorded in first_bad, as the scalar loop does.
template <typename T, int D, int Order>
void g2p_advect_block(int64_t block, const G2PLaneArgs<T, D>& a, const GridSpec<T, D>& g, T dinv, T dt, bool clamp,
                      const ClampBox<T, D, Order>& box, std::atomic<int64_t>& first_bad) {
  using L = Lanes<T>;
  using Index = LaneIndex<T>;
  constexpr int N = L::N;
  const int64_t p0 = block * N;
  const int valid = int(std::min<int64_t>(N, a.n - p0));
  constexpr int K = IntPow<BSpline<Order>::kWidth, D>::value;
  const Index particle = Index::iota(p0, a.n - 1);

  const Vec<L, D> xp = gather_vec<D>(a.x, particle);
  const LaneStencil<T, D, Order> st(xp, g);
  L grid_v[K][D];
  st.template load_nodes<D>(g, a.grid_v, grid_v);
  Vec<L, D> vp = Vec<L, D>::zero();
  Mat<L, D> Cp = Mat<L, D>::zero();
  st.for_each_node(g, [&](int k, int32_t, const L& weight, const Vec<L, D>& dpos) {
    for (int c = 0; c < D; ++c) {
      const L vi = grid_v[k][c];
      vp[c] += weight * vi;
      for (int d = 0; d < D; ++d) Cp.m[c][d] += weight * vi * dpos[d];
    }
  });
  for (int c = 0; c < D; ++c)
    for (int d = 0; d < D; ++d) Cp.m[c][d] *= dinv;

  // advect_position, with the clamp as selects
  Vec<L, D> xn;
  for (int c = 0; c < D; ++c) xn[c] = xp[c] + dt * vp[c];
  if (clamp) {
    const LaneClampBox<T, D, Order> lanes_box(box, xp);
    for (int c = 0; c < D; ++c)
      xn[c] = mpm_select(xn[c] < lanes_box.lo[c], lanes_box.lo[c],
                         mpm_select(xn[c] > lanes_box.hi[c], lanes_box.hi[c], xn[c]));
  }
  const Mat<L, D> Fp = update_deformation(gather_mat<D>(a.F, particle), Cp, L(dt));

  const int bad = ~(finite(vp) & finite(Cp) & finite(Fp)).bits() & ((1 << valid) - 1);
  if (bad != 0) record_first(first_bad, p0 + __builtin_ctz(unsigned(bad)));

  // Lanes to the [n, D] / [n, D, D] outputs: through a block-sized buffer, one particle's values at a time.
  constexpr int Outs = 2 * D + 2 * D * D;
  alignas(64) T out[Outs][N];
  for (int c = 0; c < D; ++c) {
    xn[c].store(out[c]);
    vp[c].store(out[D + c]);
    for (int d = 0; d < D; ++d) {
      Cp.m[c][d].store(out[2 * D + c * D + d]);
      Fp.m[c][d].store(out[2 * D + D * D + c * D + d]);
    }
  }
  for (int l = 0; l < valid; ++l) {
    const int64_t p = p0 + l;
    for (int c = 0; c < D; ++c) {
      a.x_new[p * D + c] = out[c][l];
      a.v_new[p * D + c] = out[D + c][l];
    }
    for (int e = 0; e < D * D; ++e) {
      a.C_new[p * D * D + e] = out[2 * D + e][l];
      a.F_new[p * D * D + e] = out[2 * D + D * D + e][l];
    }
  }
}

}  // namespace mpmtorch

#endif  // MPMTORCH_CPU_LANES
