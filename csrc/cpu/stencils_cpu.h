// Building the stencils of all particles on the CPU: checks that every stencil lies inside the grid (reporting the
// first particle that does not as a Status) and records each particle's bin of the strip schedule.
#pragma once

#include <algorithm>
#include <atomic>
#include <vector>

#include "../kernel_args.h"
#include "cpu_backend.h"
#include "mpmtorch/bspline.h"
#include "strip_schedule.h"

namespace mpmtorch {

// The box of grid nodes the stencils of a set of particles touch: [lo[a], hi[a]) along each axis a < D. Nodes
// outside it are never read by the particles' gathers, so the kernels may leave them unzeroed and skip their grid
// update. Until session 11 this was a range of rows (axis 0) only; a body covering part of the other axes left the
// kernels zeroing and updating whole rows of nodes no stencil touches.
template <int D>
struct NodeBox {
  int64_t lo[D] = {}, hi[D] = {};
  int64_t res[D] = {};  // the grid's nodes per axis

  // The box as lines of nodes along the last axis (contiguous in memory): lines() of them, line_length() nodes each.
  int64_t line_length() const { return hi[D - 1] - lo[D - 1]; }
  int64_t lines() const {
    int64_t count = 1;
    for (int a = 0; a + 1 < D; ++a) count *= hi[a] - lo[a];
    return count;
  }
  // The index of the first node of line k (k in [0, lines())).
  int64_t line_start(int64_t k) const {
    int64_t node = 0;
    for (int a = D - 2; a >= 0; --a) {
      const int64_t extent = hi[a] - lo[a];
      node += (lo[a] + k % extent) * stride(a);
      k /= extent;
    }
    return node + lo[D - 1];
  }

 private:
  int64_t stride(int a) const {
    int64_t st = 1;
    for (int b = a + 1; b < D; ++b) st *= res[b];
    return st;
  }
};

// fn(begin, end) for contiguous spans of node indices covering `box` once, in parallel in chunks of about `grain`
// nodes (whole lines).
template <int D, typename Fn>
void for_each_node_span(const NodeBox<D>& box, int64_t grain, const Fn& fn, TraceSite site = TraceSite::here()) {
  const int64_t length = box.line_length(), lines = length > 0 ? box.lines() : 0;
  cpu_parallel_for(
      0, lines, std::max<int64_t>(1, grain / std::max<int64_t>(1, length)),
      [&](int64_t begin, int64_t end) {
        for (int64_t k = begin; k < end; ++k) {
          const int64_t first = box.line_start(k);
          fn(first, first + length);
        }
      },
      site);
}

// The strip schedule's layout of a grid for stencils of order Order.
template <typename T, int D, int Order>
StripLayout grid_strips(const GridSpec<T, D>& g) {
  return strip_layout<D, BSpline<Order>::kWidth>(g.res);
}

// Each particle's bin in grid_strips(g) (StripSchedule's input). `box`, when given, receives the box of nodes all
// stencils touch (a min / max reduction: the same for any thread count).
template <typename T, int D, int Order>
Uninitialized<int64_t> stencil_bins(const T* x, int64_t n, const GridSpec<T, D>& g, Status& status,
                                    NodeBox<D>* box = nullptr) {
  using Spline = BSpline<Order>;
  constexpr int kWidth = Spline::kWidth;
  const StripLayout layout = grid_strips<T, D, Order>(g);
  Uninitialized<int64_t> bin(n);
  std::atomic<int64_t> first_bad{n};
  std::atomic<int64_t> base_min[D], base_max[D];
  for (int a = 0; a < D; ++a) {
    base_min[a] = g.res[a];
    base_max[a] = -1;
  }
  cpu_parallel_for(0, n, 1024, [&](int64_t begin, int64_t end) {
    // The loop reads only locals: its stores to bin[] could alias the captured references, which the compiler would
    // then load again for every particle. With strip_bin's constant axes: 7.0M -> 5.5M instructions for 30 steps of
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
    int64_t lo[D], hi[D], bad = n;
    for (int a = 0; a < D; ++a) {
      lo[a] = res[a];
      hi[a] = -1;
    }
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
      for (int a = 0; a < D; ++a) {
        lo[a] = base[a] < lo[a] ? base[a] : lo[a];
        hi[a] = base[a] > hi[a] ? base[a] : hi[a];
      }
    }
    if (bad < n) record_first(first_bad, bad);
    if (box != nullptr) {
      for (int a = 0; a < D; ++a) {
        record_first(base_min[a], lo[a]);
        int64_t cur = base_max[a].load();
        while (hi[a] > cur && !base_max[a].compare_exchange_weak(cur, hi[a])) {
        }
      }
    }
  });
  status = first_bad.load() < n ? outside_status<T, D>(x, first_bad.load()) : Status{};
  if (box != nullptr) {
    // Every stencil lies inside the grid once status is ok, so hi[a] <= res[a].
    for (int a = 0; a < D; ++a) {
      box->res[a] = g.res[a];
      box->lo[a] = n > 0 ? base_min[a].load() : 0;
      box->hi[a] = n > 0 ? base_max[a].load() + kWidth : 0;
    }
  }
  return bin;
}

}  // namespace mpmtorch
