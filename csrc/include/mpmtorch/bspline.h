// B-spline interpolation weights on a regular grid, as a compile-time choice of order.
//
// Units: a particle at world position x has grid coordinate xi = (x - origin) / dx. Its stencil starts at node
// `base` and spans kWidth nodes per axis; f = xi - base is the fractional coordinate inside the stencil, and the
// weight of stencil node k is N(f - k). Derivatives are taken with respect to xi (multiply by inv_dx for world).
#pragma once

#include "mpmtorch/common.h"

namespace mpmtorch {

template <int Order>
struct BSpline;

// Quadratic B-spline: 3 nodes per axis, f in [0.5, 1.5), D = dx^2 / 4 I (Hu et al. 2018).
template <>
struct BSpline<2> {
  static constexpr int kWidth = 3;
  static constexpr double kInertiaInv = 4.0;  // D^-1 = kInertiaInv / dx^2
  // Smallest and largest xi whose stencil lies inside nodes [0, res): base = floor(xi - 0.5) in [0, res - 3].
  static constexpr double kLowMargin = 0.5;
  static constexpr double kHighMargin = 1.5;  // xi < res - kHighMargin
  template <typename T>
  MPM_HOST_DEVICE static int64_t base(T xi) {
    return static_cast<int64_t>(mpm_floor(xi - T(0.5)));
  }
  template <typename T>
  MPM_HOST_DEVICE static void weights(T f, T* w, T* dw) {
    const T a = T(1.5) - f, b = f - T(1), c = f - T(0.5);
    w[0] = T(0.5) * a * a;
    w[1] = T(0.75) - b * b;
    w[2] = T(0.5) * c * c;
    dw[0] = -a;
    dw[1] = T(-2) * b;
    dw[2] = c;
  }
};

// Cubic B-spline: 4 nodes per axis, f in [1, 2), D = dx^2 / 3 I (the seed program's kernel).
template <>
struct BSpline<3> {
  static constexpr int kWidth = 4;
  static constexpr double kInertiaInv = 3.0;
  static constexpr double kLowMargin = 1.0;   // base = floor(xi) - 1 >= 0
  static constexpr double kHighMargin = 2.0;  // base <= res - 4
  template <typename T>
  MPM_HOST_DEVICE static int64_t base(T xi) {
    return static_cast<int64_t>(mpm_floor(xi)) - 1;
  }
  template <typename T>
  MPM_HOST_DEVICE static void weights(T f, T* w, T* dw) {
    const T u0 = T(2) - f;  // distance to node 0, in (0, 1]
    const T d1 = f - T(1);  // distance to node 1, in [0, 1)
    const T u2 = T(2) - f;  // distance to node 2, in (0, 1]
    const T u3 = f - T(1);  // 2 - distance to node 3, in [0, 1)
    w[0] = u0 * u0 * u0 / T(6);
    w[1] = T(0.5) * d1 * d1 * d1 - d1 * d1 + T(2) / T(3);
    w[2] = T(0.5) * u2 * u2 * u2 - u2 * u2 + T(2) / T(3);
    w[3] = u3 * u3 * u3 / T(6);
    dw[0] = T(-0.5) * u0 * u0;
    dw[1] = T(1.5) * d1 * d1 - T(2) * d1;
    dw[2] = -(T(1.5) * u2 * u2 - T(2) * u2);
    dw[3] = T(0.5) * u3 * u3;
  }
};

// Grid geometry: node i (a multi-index) sits at origin + i * dx; nodes are stored row-major, last axis fastest.
template <typename T, int D>
struct GridSpec {
  T origin[D];
  T dx;
  T inv_dx;
  int64_t res[D];
  // Batched scenes (the substep ops' `tiles`): nodes per scene along axis 0, the scenes' grids laid back to back
  // along that axis; 0 for one scene. Only the position clamp reads it (advect.h): stencils index the whole grid.
  int64_t tile_rows = 0;
  MPM_HOST_DEVICE int64_t num_nodes() const {
    int64_t n = 1;
    for (int a = 0; a < D; ++a) n *= res[a];
    return n;
  }
};

// The per-particle stencil: base node, 1D weights and their xi-derivatives per axis.
template <typename T, int D, int Order>
struct Stencil {
  static constexpr int kWidth = BSpline<Order>::kWidth;
  static constexpr int kSize = IntPow<kWidth, D>::value;
  int64_t base[D];
  T f[D];
  T w[D][kWidth];
  T dw[D][kWidth];

  // Returns false (and leaves the stencil unusable) when any stencil node would fall outside [0, res).
  MPM_HOST_DEVICE bool build(const Vec<T, D>& x, const GridSpec<T, D>& g) {
    bool inside = true;
    for (int a = 0; a < D; ++a) {
      const T xi = (x[a] - g.origin[a]) * g.inv_dx;
      // Compare in floating point first: a huge or non-finite xi would overflow the integer cast.
      inside = inside && (xi >= T(BSpline<Order>::kLowMargin)) &&
               (xi < T(g.res[a]) - T(BSpline<Order>::kHighMargin));
      if (!inside) return false;
      base[a] = BSpline<Order>::base(xi);
      inside = inside && base[a] >= 0 && base[a] + kWidth <= g.res[a];
      f[a] = xi - T(base[a]);
      BSpline<Order>::weights(f[a], w[a], dw[a]);
    }
    return inside;
  }

  // Every stencil node in row-major order (last axis fastest), as fn(flat, weight, dpos) or, with WithGrad,
  // fn(flat, weight, grad_weight, dpos): the flat node index, the weight prod_a w_a, its world-space gradient and the
  // world-space offset dpos = x_i - x_p. The transfers visit 9-64 nodes per particle and this is their inner loop, so
  // the loops walk the axes with an incremental row index and per-axis offsets computed once per particle (decoding
  // a node number k into per-axis offsets per node cost the CPU kernels a third of their time).
  template <bool WithGrad = false, typename Fn>
  MPM_HOST_DEVICE void for_each_node(const GridSpec<T, D>& g, Fn&& fn) const {
    static_assert(D == 2 || D == 3, "stencils are 2D or 3D");
    T dpos_axis[D][kWidth];
    for (int a = 0; a < D; ++a)
      for (int i = 0; i < kWidth; ++i) dpos_axis[a][i] = (T(i) - f[a]) * g.dx;
    Vec<T, D> dpos, gw;
    if constexpr (D == 2) {
      MPM_UNROLL
      for (int i = 0; i < kWidth; ++i) {
        const int64_t row = (base[0] + i) * g.res[1] + base[1];
        dpos[0] = dpos_axis[0][i];
        MPM_UNROLL
        for (int j = 0; j < kWidth; ++j) {
          dpos[1] = dpos_axis[1][j];
          const T weight = w[0][i] * w[1][j];
          if constexpr (WithGrad) {
            gw[0] = dw[0][i] * g.inv_dx * w[1][j];
            gw[1] = dw[1][j] * g.inv_dx * w[0][i];
            fn(row + j, weight, gw, dpos);
          } else {
            fn(row + j, weight, dpos);
          }
        }
      }
    } else {
      MPM_UNROLL
      for (int i = 0; i < kWidth; ++i) {
        dpos[0] = dpos_axis[0][i];
        MPM_UNROLL
        for (int j = 0; j < kWidth; ++j) {
          const int64_t row = ((base[0] + i) * g.res[1] + (base[1] + j)) * g.res[2] + base[2];
          dpos[1] = dpos_axis[1][j];
          const T wij = w[0][i] * w[1][j];
          MPM_UNROLL
          for (int k = 0; k < kWidth; ++k) {
            dpos[2] = dpos_axis[2][k];
            const T weight = wij * w[2][k];
            if constexpr (WithGrad) {
              gw[0] = dw[0][i] * g.inv_dx * w[1][j] * w[2][k];
              gw[1] = dw[1][j] * g.inv_dx * w[0][i] * w[2][k];
              gw[2] = dw[2][k] * g.inv_dx * w[0][i] * w[1][j];
              fn(row + k, weight, gw, dpos);
            } else {
              fn(row + k, weight, dpos);
            }
          }
        }
      }
    }
  }
};

}  // namespace mpmtorch
