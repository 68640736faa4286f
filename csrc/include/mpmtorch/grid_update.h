// Grid update of one node, beside its VJP:
//   u = (mv)_i / m_i  where m_i > mass_threshold, else the node is inactive (v_i = 0, no gradient);
//   u += dt g;  u *= (1 - dt drag);  walls.
// Walls: per axis a low and a high wall, each with a kind and a band thickness in nodes. A node with
// index i_a < band_lo is in the low wall, i_a >= res_a - band_hi in the high wall.
//   sticky: v = 0.  slip: the component into the wall is removed (v_a = max(v_a, 0) at the low wall, as in
//   mpm88 / DiffTaichi: the body may leave the wall, never enter it).
// Batched scenes: B scenes' grids laid back to back along axis 0 (tile_rows = res_0 / B nodes each) get their walls
// at their own faces: along axis 0 a node's wall index is i_0 mod tile_rows, against tile_rows (tile_rows = res_0
// for one scene, where this is the plain rule).
#pragma once

#include "mpmtorch/common.h"

namespace mpmtorch {

enum WallKind : int32_t { kWallNone = 0, kWallSlip = 1, kWallSticky = 2 };

template <typename T, int D>
struct GridUpdateParams {
  T dt;
  T gravity[D];
  T damping;  // 1 - dt * drag
  T mass_threshold;
  int32_t wall_kind[D][2];  // [axis][0 = low, 1 = high]
  int64_t wall_band[D][2];
  int64_t res[D];
  int64_t tile_rows;  // nodes per scene along axis 0 (res[0] for one scene)
};

// Per-component pass mask of the walls: keep[a] = false where the wall zeroed component a.
template <typename T, int D>
MPM_HOST_DEVICE void apply_walls(const GridUpdateParams<T, D>& p, int64_t flat, Vec<T, D>& u, bool* keep) {
  int64_t idx[D];
  int64_t rem = flat;
  for (int a = D - 1; a >= 0; --a) {
    idx[a] = rem % p.res[a];
    rem /= p.res[a];
  }
  if (p.tile_rows != p.res[0]) idx[0] %= p.tile_rows;  // the node's row inside its own scene's tile
  for (int a = 0; a < D; ++a) keep[a] = true;
  for (int a = 0; a < D; ++a) {
    const int64_t r = a == 0 ? p.tile_rows : p.res[a];
    for (int side = 0; side < 2; ++side) {
      const int32_t kind = p.wall_kind[a][side];
      if (kind == kWallNone) continue;
      const bool in_band = side == 0 ? idx[a] < p.wall_band[a][0] : idx[a] >= r - p.wall_band[a][1];
      if (!in_band) continue;
      if (kind == kWallSticky) {
        for (int b = 0; b < D; ++b) keep[b] = false;
      } else if (kind == kWallSlip) {
        const bool into_wall = side == 0 ? u[a] < T(0) : u[a] > T(0);
        if (into_wall) keep[a] = false;
      }
    }
  }
  for (int a = 0; a < D; ++a)
    if (!keep[a]) u[a] = T(0);
}

// Returns the node's velocity. Inactive nodes (mass at or below the threshold) get zero.
template <typename T, int D>
MPM_HOST_DEVICE Vec<T, D> grid_update_node(const GridUpdateParams<T, D>& p, int64_t flat, T mass,
                                           const Vec<T, D>& momentum) {
  Vec<T, D> u = Vec<T, D>::zero();
  if (!(mass > p.mass_threshold)) return u;
  for (int a = 0; a < D; ++a) u[a] = (momentum[a] / mass + p.dt * p.gravity[a]) * p.damping;
  bool keep[D];
  apply_walls(p, flat, u, keep);
  return u;
}

// VJP of grid_update_node: dL/dm_i and dL/d(mv)_i from dL/dv_i. Recomputes the wall mask from the forward values.
template <typename T, int D>
MPM_HOST_DEVICE void grid_update_node_vjp(const GridUpdateParams<T, D>& p, int64_t flat, T mass,
                                          const Vec<T, D>& momentum, const Vec<T, D>& grad_v, T& grad_mass,
                                          Vec<T, D>& grad_momentum) {
  grad_mass = T(0);
  grad_momentum = Vec<T, D>::zero();
  if (!(mass > p.mass_threshold)) return;
  Vec<T, D> u;
  for (int a = 0; a < D; ++a) u[a] = (momentum[a] / mass + p.dt * p.gravity[a]) * p.damping;
  bool keep[D];
  apply_walls(p, flat, u, keep);
  const T inv_m = T(1) / mass;
  for (int a = 0; a < D; ++a) {
    const T gu = keep[a] ? grad_v[a] * p.damping : T(0);  // dL/d(mv/m)
    grad_momentum[a] = gu * inv_m;
    grad_mass -= gu * momentum[a] * inv_m * inv_m;
  }
}

}  // namespace mpmtorch
