// End of a substep for one particle, beside its VJP:  x' = x + dt v'  (optionally clamped into the region where
// the stencil fits the grid),  F' = (I + dt C') F  with C' the APIC matrix just gathered by G2P (the new C: the same
// convention as mpm88 and DiffTaichi, used everywhere in mpmtorch).
#pragma once

#include "mpmtorch/bspline.h"

namespace mpmtorch {

// Clamp box for positions, shrunk by kClampSlack cells inside the region where the stencil fits the grid. With
// scenes tiled along axis 0 (g.tile_rows > 0) the box is the first scene's, shifted per particle to its own tile
// (tile_width apart), so a particle is clamped at its own scene's faces and never crosses into the next scene.
template <typename T, int D, int Order>
struct ClampBox {
  static constexpr double kClampSlack = 1e-3;
  T lo[D], hi[D];
  T tile_width = T(0);  // world length of one tile along axis 0; 0: one scene, no shift
  T origin0;
  MPM_HOST_DEVICE explicit ClampBox(const GridSpec<T, D>& g) {
    const bool tiled = g.tile_rows > 0 && g.tile_rows < g.res[0];
    for (int a = 0; a < D; ++a) {
      const int64_t r = (a == 0 && tiled) ? g.tile_rows : g.res[a];
      lo[a] = g.origin[a] + T(BSpline<Order>::kLowMargin + kClampSlack) * g.dx;
      hi[a] = g.origin[a] + (T(r) - T(BSpline<Order>::kHighMargin + kClampSlack)) * g.dx;
    }
    origin0 = g.origin[0];
    if (tiled) tile_width = T(g.tile_rows) * g.dx;
  }
  // The shift of the box along axis 0 for a particle at x (its tile's offset; 0 for one scene).
  MPM_HOST_DEVICE T shift(const Vec<T, D>& x) const {
    return tile_width > T(0) ? mpm_floor((x[0] - origin0) / tile_width) * tile_width : T(0);
  }
};

// Returns the new position; inside[a] is false where the clamp was active (the gradient of that component is 0).
template <typename T, int D, int Order>
MPM_HOST_DEVICE Vec<T, D> advect_position(const Vec<T, D>& x, const Vec<T, D>& v_new, T dt, bool clamp,
                                          const ClampBox<T, D, Order>& box, bool* inside) {
  Vec<T, D> xn;
  const T shift0 = clamp ? box.shift(x) : T(0);  // the tile of the step's input position
  for (int a = 0; a < D; ++a) {
    xn[a] = x[a] + dt * v_new[a];
    inside[a] = true;
    if (clamp) {
      const T lo = a == 0 ? box.lo[0] + shift0 : box.lo[a], hi = a == 0 ? box.hi[0] + shift0 : box.hi[a];
      if (xn[a] < lo) {
        xn[a] = lo;
        inside[a] = false;
      } else if (xn[a] > hi) {
        xn[a] = hi;
        inside[a] = false;
      }
    }
  }
  return xn;
}

template <typename T, int D>
MPM_HOST_DEVICE Mat<T, D> update_deformation(const Mat<T, D>& F, const Mat<T, D>& C_new, T dt) {
  Mat<T, D> L = Mat<T, D>::identity();
  for (int i = 0; i < D; ++i)
    for (int j = 0; j < D; ++j) L.m[i][j] += dt * C_new.m[i][j];
  return matmul(L, F);
}

// VJP of update_deformation: dL/dC' += dt G F^T, dL/dF = (I + dt C')^T G.
template <typename T, int D>
MPM_HOST_DEVICE void update_deformation_vjp(const Mat<T, D>& F, const Mat<T, D>& C_new, T dt, const Mat<T, D>& G,
                                            Mat<T, D>& grad_C_new, Mat<T, D>& grad_F) {
  const Mat<T, D> GFt = matmul_nt(G, F);
  for (int i = 0; i < D; ++i)
    for (int j = 0; j < D; ++j) grad_C_new.m[i][j] += dt * GFt.m[i][j];
  Mat<T, D> L = Mat<T, D>::identity();
  for (int i = 0; i < D; ++i)
    for (int j = 0; j < D; ++j) L.m[i][j] += dt * C_new.m[i][j];
  grad_F = matmul_tn(L, G);
}

}  // namespace mpmtorch
