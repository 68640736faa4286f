// Building the stencils of all particles on the CPU: checks that every stencil lies inside the grid (reporting the
// first particle that does not as a Status) and records each particle's bin of the strip schedule.
#pragma once

#include <algorithm>
#include <atomic>
#include <cstdlib>
#include <vector>

#include "../kernel_args.h"
#include "cpu_backend.h"
#include "lanes.h"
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

// What stencil_bins reads of the grid, as values (its loops read only locals: their stores to the bins could alias
// anything they reach through a reference or pointer, which the compiler would then load again for every particle).
template <typename T, int D, int Order>
struct BinGrid {
  StripLayout cut;
  T origin[D], high[D];  // xi < high[a]: the stencil ends inside the grid along axis a
  T inv_dx, low;         // xi >= low: it starts inside
  int64_t res[D];
  BinGrid(const GridSpec<T, D>& g, const StripLayout& layout)
      : cut(layout), inv_dx(g.inv_dx), low(T(BSpline<Order>::kLowMargin)) {
    for (int a = 0; a < D; ++a) {
      origin[a] = g.origin[a];
      high[a] = T(g.res[a]) - T(BSpline<Order>::kHighMargin);
      res[a] = g.res[a];
    }
  }
};

#if defined(MPMTORCH_CPU_LANES)
// The bins of the N consecutive particles p0 .. p0 + N - 1 in lanes (N = Lanes<T>::N), the same values as the scalar
// loop of stencil_bins, and each lane's base folded into lo / hi (per lane; whole numbers as T). Returns false, and
// writes nothing, where a lane's stencil is not inside the grid: the scalar loop then redoes the block and reports
// the particle.
template <typename T, int D, int Order>
inline bool stencil_bins_lanes(const T* x, int64_t p0, const BinGrid<T, D, Order>& grid, int64_t* bin,
                               Lanes<T>* lo, Lanes<T>* hi) {
  using L = Lanes<T>;
  constexpr int W = BSpline<Order>::kWidth;
  const Vec<L, D> xv = gather_vec<D>(x, LaneIndex<T>::iota(p0, p0 + L::N - 1));
  L base[D];
  LaneMask<T> inside;
  for (int a = 0; a < D; ++a) {
    const L xi = (xv[a] - grid.origin[a]) * grid.inv_dx;
    base[a] = Order == 2 ? mpm_floor(xi - T(0.5)) : mpm_floor(xi) - T(1);  // BSpline<Order>::base
    // As the scalar loop's tests: the float test first (false for NaN); the node test on whole numbers, exact in T.
    const LaneMask<T> in_axis = (xi >= L(grid.low)) & (xi < L(grid.high[a])) & (base[a] >= L(T(0))) &
                                (base[a] + T(W) <= L(T(grid.res[a])));
    inside = a == 0 ? in_axis : inside & in_axis;
  }
  if (inside.bits() != (1 << L::N) - 1) return false;
  using Index = typename LaneIndex<T>::Reg;
  Index b = whole_to_index(base[0]).i / W;
  for (int a = 1; a < kCutAxes<D>; ++a) b = b * int32_t(grid.cut.strips[a]) + whole_to_index(base[a]).i / W;
  for (int l = 0; l < L::N; ++l) bin[p0 + l] = b[l];
  for (int a = 0; a < D; ++a) {
    lo[a] = mpm_select(base[a] < lo[a], base[a], lo[a]);
    hi[a] = mpm_select(base[a] > hi[a], base[a], hi[a]);
  }
  return true;
}

// MPMTORCH_SCALAR_BINS=1 (read once per process) bins every particle with stencil_bins' scalar loop, for the test
// that the lanes give the same schedule (tests/test_cpu_lanes.py) and for timing the two.
inline bool scalar_bins_forced() {
  static const bool forced = [] {
    const char* value = std::getenv("MPMTORCH_SCALAR_BINS");
    return value != nullptr && value[0] != '\0' && value[0] != '0';
  }();
  return forced;
}
#endif

// No work of the caller's in stencil_bins' chunks.
struct NoChunkWork {
  void operator()(int64_t, int64_t) const {}
};

// Each particle's bin in grid_strips(g) (StripSchedule's input). `box`, when given, receives the box of nodes all
// stencils touch (a min / max reduction: the same for any thread count). `chunk_work(begin, end)` runs after the
// binning of each chunk [begin, end) of particles, in the same parallel region: the substep evaluates its stress
// there instead of in a region of its own.
template <typename T, int D, int Order, typename ChunkWork = NoChunkWork>
Uninitialized<int64_t> stencil_bins(const T* x, int64_t n, const GridSpec<T, D>& g, Status& status,
                                    NodeBox<D>* box = nullptr, const ChunkWork& chunk_work = ChunkWork{}) {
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
  const BinGrid<T, D, Order> bin_grid(g, layout);
  cpu_parallel_for(0, n, 1024, [&](int64_t begin, int64_t end) {
    // Locals only (BinGrid). Full blocks of particles in lanes (stencil_bins_lanes): the binning loop 15.2M -> 3.5M
    // instructions for two 30-step forwards of the peer 128² disk (callgrind; the scalar loop of the same build,
    // MPMTORCH_SCALAR_BINS=1, 15.2M).
    const T* const xs = x;
    int64_t* const out = bin.data();
    const BinGrid<T, D, Order> grid = bin_grid;
    int64_t lo[D], hi[D], bad = n;
    for (int a = 0; a < D; ++a) {
      lo[a] = grid.res[a];
      hi[a] = -1;
    }
    int64_t p = begin;
#if defined(MPMTORCH_CPU_LANES)
    using L = Lanes<T>;
    const bool lanes = n * D < INT32_MAX && !scalar_bins_forced();  // the lanes' int32 gather indices
    L lane_lo[D], lane_hi[D];
    for (int a = 0; a < D; ++a) {
      lane_lo[a] = L(T(grid.res[a]));
      lane_hi[a] = L(T(-1));
    }
#endif
    while (p < end) {
      int64_t stop = end;
#if defined(MPMTORCH_CPU_LANES)
      // Full blocks in lanes; a block with a particle outside the grid (its lanes wrote nothing) and the part-filled
      // tail go through the scalar loop below.
      if (lanes) {
        while (p + L::N <= end && stencil_bins_lanes<T, D, Order>(xs, p, grid, out, lane_lo, lane_hi)) p += L::N;
        stop = std::min(end, p + L::N);
      }
#endif
      for (; p < stop; ++p) {
        // Only the bounds and the first stencil node: the weights are computed where they are used.
        int64_t base[D];
        bool inside = true;
        for (int a = 0; a < D; ++a) {
          const T xi = (xs[p * D + a] - grid.origin[a]) * grid.inv_dx;
          const bool in_axis = xi >= grid.low && xi < grid.high[a];  // false for NaN
          // The integer test keeps the no-out-of-bounds guarantee independent of rounding; the float test keeps
          // the conversion defined (a NaN or huge xi is converted as `low`).
          const int64_t b = Spline::base(in_axis ? xi : grid.low);
          inside = inside && in_axis && b >= 0 && b + kWidth <= grid.res[a];
          base[a] = b;
        }
        if (!inside) {
          bad = p < bad ? p : bad;
          for (int a = 0; a < D; ++a) base[a] = 0;
        }
        out[p] = strip_bin<D, kWidth>(grid.cut, base);
        for (int a = 0; a < D; ++a) {
          lo[a] = base[a] < lo[a] ? base[a] : lo[a];
          hi[a] = base[a] > hi[a] ? base[a] : hi[a];
        }
      }
    }
#if defined(MPMTORCH_CPU_LANES)
    for (int a = 0; a < D; ++a)
      for (int l = 0; l < L::N; ++l) {
        lo[a] = std::min(lo[a], int64_t(lane_lo[a].v[l]));
        hi[a] = std::max(hi[a], int64_t(lane_hi[a].v[l]));
      }
#endif
    chunk_work(begin, end);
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
