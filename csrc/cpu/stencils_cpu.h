// Building the stencils of all particles on the CPU: checks that every stencil lies inside the grid (reporting the
// first particle that does not as a Status) and records each particle's first stencil row for the strip schedule.
#pragma once

#include <atomic>
#include <vector>

#include "../kernel_args.h"
#include "cpu_backend.h"
#include "mpmtorch/bspline.h"

namespace mpmtorch {

// The grid rows (axis 0) the stencils of a set of particles touch: [lo, hi). Nodes outside it are never read by the
// particles' gathers, so the kernels may leave them unzeroed and skip their grid update.
struct RowRange {
  int64_t lo = 0, hi = 0;
};

// `rows`, when given, receives the rows all stencils touch (a min / max reduction: the same for any thread count).
template <typename T, int D, int Order>
std::vector<int64_t> stencil_base_rows(const T* x, int64_t n, const GridSpec<T, D>& g, Status& status,
                                       RowRange* rows = nullptr) {
  std::vector<int64_t> base_row(n);
  std::atomic<int64_t> first_bad{n};
  std::atomic<int64_t> row_min{g.res[0]}, row_max{-1};
  cpu_parallel_for(0, n, 1024, [&](int64_t begin, int64_t end) {
    int64_t lo = g.res[0], hi = -1;
    for (int64_t p = begin; p < end; ++p) {
      // Only the bounds and the first stencil row: the weights are computed where they are used.
      bool inside = true;
      for (int a = 0; a < D; ++a) {
        const T xi = (x[p * D + a] - g.origin[a]) * g.inv_dx;
        inside = inside && (xi >= T(BSpline<Order>::kLowMargin)) &&
                 (xi < T(g.res[a]) - T(BSpline<Order>::kHighMargin));
        if (!inside) break;
        // The float test implies this; the integer test keeps the no-out-of-bounds guarantee independent of rounding.
        const int64_t b = BSpline<Order>::base(xi);
        inside = b >= 0 && b + BSpline<Order>::kWidth <= g.res[a];
        if (a == 0) base_row[p] = b;
      }
      if (!inside) {
        record_first(first_bad, p);
        base_row[p] = 0;
      }
      lo = base_row[p] < lo ? base_row[p] : lo;
      hi = base_row[p] > hi ? base_row[p] : hi;
    }
    if (rows != nullptr) {
      record_first(row_min, lo);
      int64_t cur = row_max.load();
      while (hi > cur && !row_max.compare_exchange_weak(cur, hi)) {
      }
    }
  });
  status = first_bad.load() < n ? outside_status<T, D>(x, first_bad.load()) : Status{};
  if (rows != nullptr) {
    // Every stencil lies inside the grid once status is ok, so hi <= res[0].
    rows->lo = n > 0 ? row_min.load() : 0;
    rows->hi = n > 0 ? row_max.load() + BSpline<Order>::kWidth : 0;
  }
  return base_row;
}

}  // namespace mpmtorch
