// The forward substep's last pass (G2P, advection, F update) over a block of particles in SIMD lanes (lanes.h).
// The same arithmetic as g2p_particle, advect_position and update_deformation (mpmtorch/transfer.h, advect.h) per
// lane; the gathers of the grid velocities are real AVX2 gathers (vgatherdps), which GCC does not emit for the scalar
// loop vectorized by `omp simd` (README, Speed). The scalar loop stays the path of the baseline level.
#pragma once

#include "lanes.h"

#if defined(MPMTORCH_CPU_LANES)

#include <algorithm>
#include <atomic>
#include <climits>

#include "cpu_backend.h"
#include "mpmtorch/advect.h"
#include "mpmtorch/bspline.h"

namespace mpmtorch {

// Whether the int32 lane indices can address the particle arrays and the grid velocities of this call.
template <typename T, int D>
bool lanes_fit(int64_t n, int64_t nodes) {
  return n * D * D < INT32_MAX && nodes * D < INT32_MAX;
}

// Where the pass reads and writes: particle arrays are [n, D] / [n, D, D], grid_v is [nodes, D].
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
  constexpr int W = BSpline<Order>::kWidth;
  const int64_t p0 = block * N;
  const int valid = int(std::min<int64_t>(N, a.n - p0));
  const Index particle = Index::iota(p0, a.n - 1);

  Vec<L, D> xp;
  for (int c = 0; c < D; ++c) xp[c] = L::gather(a.x, particle * D + c);
  // The stencil (Stencil::build without the bounds test: stencil_base_rows checked every particle before this pass).
  L w[D][W], dw[D][W], dpos_axis[D][W];
  Index base = {};  // flat index of the stencil's first node
  for (int c = 0; c < D; ++c) {
    const L xi = (xp[c] - g.origin[c]) * g.inv_dx;
    const L b = Order == 2 ? mpm_floor(xi - T(0.5)) : mpm_floor(xi) - T(1);  // BSpline<Order>::base
    const L f = xi - b;
    BSpline<Order>::weights(f, w[c], dw[c]);
    for (int i = 0; i < W; ++i) dpos_axis[c][i] = (T(i) - f) * g.dx;
    base = base * int32_t(g.res[c]) + whole_to_index(b);
  }
  base = base * D;

  Vec<L, D> vp = Vec<L, D>::zero();
  Mat<L, D> Cp = Mat<L, D>::zero();
  auto gather_node = [&](int32_t node_offset, const L& weight, const Vec<L, D>& dpos) {
    const Index at = base + node_offset * D;
    for (int c = 0; c < D; ++c) {
      const L vi = L::gather(a.grid_v, at + c);
      vp[c] += weight * vi;
      for (int d = 0; d < D; ++d) Cp.m[c][d] += weight * vi * dpos[d];
    }
  };
  Vec<L, D> dpos;
  if constexpr (D == 2) {
    MPM_UNROLL
    for (int i = 0; i < W; ++i) {
      dpos[0] = dpos_axis[0][i];
      MPM_UNROLL
      for (int j = 0; j < W; ++j) {
        dpos[1] = dpos_axis[1][j];
        gather_node(int32_t(i * g.res[1] + j), w[0][i] * w[1][j], dpos);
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
          gather_node(int32_t((i * g.res[1] + j) * g.res[2] + k), wij * w[2][k], dpos);
        }
      }
    }
  }
  for (int c = 0; c < D; ++c)
    for (int d = 0; d < D; ++d) Cp.m[c][d] *= dinv;

  // advect_position, with the clamp as selects
  Vec<L, D> xn;
  const L shift0 = clamp && box.tile_width > T(0)
                       ? mpm_floor((xp[0] - box.origin0) / box.tile_width) * box.tile_width
                       : L(T(0));
  for (int c = 0; c < D; ++c) {
    xn[c] = xp[c] + dt * vp[c];
    if (clamp) {
      const L lo = c == 0 ? box.lo[0] + shift0 : L(box.lo[c]);
      const L hi = c == 0 ? box.hi[0] + shift0 : L(box.hi[c]);
      xn[c] = where(xn[c] < lo, lo, where(xn[c] > hi, hi, xn[c]));
    }
  }

  Mat<L, D> Fp;
  for (int c = 0; c < D; ++c)
    for (int d = 0; d < D; ++d) Fp.m[c][d] = L::gather(a.F, particle * (D * D) + (c * D + d));
  Fp = update_deformation(Fp, Cp, L(dt));

  const int bad = ~(finite(vp) & finite(Cp) & finite(Fp)).bits() & ((1 << valid) - 1);
  if (bad != 0) record_first(first_bad, p0 + __builtin_ctz(unsigned(bad)));

  // Lanes to the [n, D] / [n, D, D] outputs: through a block-sized buffer, one particle's values at a time.
  constexpr int K = 2 * D + 2 * D * D;
  alignas(32) T out[K][N];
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
