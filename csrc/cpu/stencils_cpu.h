// Building the stencils of all particles on the CPU: checks that every stencil lies inside the grid (reporting the
// first particle that does not as a Status) and records each particle's bin of the strip schedule.
#pragma once

#include <atomic>
#include <vector>

#include "../kernel_args.h"
#include "cpu_backend.h"
#include "mpmtorch/bspline.h"
#include "strip_schedule.h"

namespace mpmtorch {

// The grid rows (axis 0) the stencils of a set of particles touch: [lo, hi). Nodes outside it are never read by the
// particles' gathers, so the kernels may leave them unzeroed and skip their grid update.
struct RowRange {
  int64_t lo = 0, hi = 0;
};

// The strip schedule's layout of a grid for stencils of order Order.
template <typename T, int D, int Order>
StripLayout grid_strips(const GridSpec<T, D>& g) {
  return strip_layout<D, BSpline<Order>::kWidth>(g.res);
}

// Each particle's bin in grid_strips(g) (StripSchedule's input). `rows`, when given, receives the rows all stencils
// touch (a min / max reduction: the same for any thread count).
template <typename T, int D, int Order>
Uninitialized<int64_t> stencil_bins(const T* x, int64_t n, const GridSpec<T, D>& g, Status& status,
                                    RowRange* rows = nullptr) {
  using Spline = BSpline<Order>;
  constexpr int kWidth = Spline::kWidth;
  const StripLayout layout = grid_strips<T, D, Order>(g);
  Uninitialized<int64_t> bin(n);
  std::atomic<int64_t> first_bad{n};
  std::atomic<int64_t> row_min{g.res[0]}, row_max{-1};
  cpu_parallel_for(0, n, 1024, [&](int64_t begin, int64_t end) {
    // The loop reads only locals: its stores to bin[] could alias the captured references, which the compiler would
    // then load again for every particle. With strip_bin's constant axes: 7.0M -> 5.0M instructions for 30 steps of
    // the peer 128² disk (callgrind).
    const T* const xs = x;
    int64_t* const out = bin.data();
    const StripLayout cut = layout;
    const T inv_dx = g.inv_dx, low = T(Spline::kLowMargin);
    T origin[D], high[D];
    int64_t res[D];
    for (int a = 0; a < D; ++a) {
      origin[a] = g.origin[a];
      high[a] = T(g.res[a]) - T(Spline::kHighMargin);
      res[a] = g.res[a];
    }
    int64_t lo = res[0], hi = -1, bad = n;
    for (int64_t p = begin; p < end; ++p) {
      // Only the bounds and the first stencil node: the weights are computed where they are used.
      int64_t base[D];
      bool inside = true;
      for (int a = 0; a < D; ++a) {
        const T xi = (xs[p * D + a] - origin[a]) * inv_dx;
        const bool in_axis = xi >= low && xi < high[a];  // false for NaN
        // The integer test keeps the no-out-of-bounds guarantee independent of rounding; the float test keeps the
        // conversion defined (a NaN or huge xi is converted as `low`).
        const int64_t b = Spline::base(in_axis ? xi : low);
        inside = inside && in_axis && b >= 0 && b + kWidth <= res[a];
        base[a] = b;
      }
      if (!inside) {
        bad = p < bad ? p : bad;
        for (int a = 0; a < D; ++a) base[a] = 0;
      }
      out[p] = strip_bin<D, kWidth>(cut, base);
      lo = base[0] < lo ? base[0] : lo;
      hi = base[0] > hi ? base[0] : hi;
    }
    if (bad < n) record_first(first_bad, bad);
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
    rows->hi = n > 0 ? row_max.load() + kWidth : 0;
  }
  return bin;
}

}  // namespace mpmtorch
