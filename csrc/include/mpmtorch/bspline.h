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

  // Stencil node k (0 <= k < kSize): per-axis offsets, flat node index, weight, world-space weight gradient and
  // world-space offset x_i - x_p.
  MPM_HOST_DEVICE void node(int k, const GridSpec<T, D>& g, int64_t& flat, T& weight, Vec<T, D>& grad_weight,
                            Vec<T, D>& dpos) const {
    int off[D];
    int rem = k;
    for (int a = D - 1; a >= 0; --a) {
      off[a] = rem % kWidth;
      rem /= kWidth;
    }
    flat = 0;
    weight = T(1);
    for (int a = 0; a < D; ++a) {
      flat = flat * g.res[a] + (base[a] + off[a]);
      weight *= w[a][off[a]];
      dpos[a] = (T(off[a]) - f[a]) * g.dx;
    }
    for (int a = 0; a < D; ++a) {
      T gw = dw[a][off[a]] * g.inv_dx;
      for (int b = 0; b < D; ++b)
        if (b != a) gw *= w[b][off[b]];
      grad_weight[a] = gw;
    }
  }
};

}  // namespace mpmtorch
