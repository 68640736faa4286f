// Deterministic parallel scatter on the CPU.
//
// Particles are binned by the strip of grid rows (axis 0) their stencil starts in; a strip is kWidth rows tall, so
// the stencils of strips s and s + 2 never touch the same node. Even strips run in parallel, then odd strips; inside
// a strip particles run sequentially in index order. Each node therefore receives its contributions in an order
// fixed by the input alone: same input -> same bits, whatever torch.get_num_threads() is.
//
// In 3D the grid is cut along all three axes, into bins of kWidth³ nodes run in 8 phases (the parities of the three
// bin indices): two bins of one phase differ by 2 or more along some axis, so they touch no common node. A body covers
// few strips of a 3D grid (the peer benchmark's 48³ ball: six, three a phase; its 32³ ball: four), and three strips
// cannot be shared evenly by two threads; cut along three axes, a phase has 4-17 bins to share
// (scripts/strip_balance.py). In 2D the strips stay uncut: two more phases would cost two more parallel regions in
// every scatter pass of a step that takes a tenth of a millisecond.
//
// Which thread runs which bin does not change any bits, so the bins of a phase are dealt to the threads in contiguous
// runs of about equal particle counts (not of equal bin counts: a body covers part of the grid).
// The binning itself is a stable counting sort, run in chunks of particles in parallel (one chunk per thread or more);
// its result does not depend on the chunking.
#pragma once

#include <algorithm>
#include <cstdint>
#include <memory>
#include <vector>

#include "parallel_cpu.h"

namespace mpmtorch {

// The number of axes the schedule cuts a D-dimensional grid along: all three in 3D, axis 0 alone (strips) in 2D.
template <int D>
constexpr int kCutAxes = D == 3 ? 3 : 1;

// How a grid is cut into the schedule's bins: strips[a] bins along each of the first `axes` axes (1 along the
// others). Bin (i0, i1, i2) is (i0 * strips[1] + i1) * strips[2] + i2.
struct StripLayout {
  int axes = 1;
  int64_t strips[3] = {0, 1, 1};
  int64_t bins() const { return strips[0] * strips[1] * strips[2]; }
};

// The layout for a D-dimensional grid of `res` nodes per axis and stencils `Width` nodes wide.
template <int D, int Width>
StripLayout strip_layout(const int64_t* res) {
  StripLayout layout;
  layout.axes = kCutAxes<D>;
  for (int a = 0; a < layout.axes; ++a) layout.strips[a] = (res[a] + Width - 1) / Width;
  return layout;
}

// The bin of a stencil whose first node is base[0..D), in strip_layout<D, Width>'s layout. The cut axes and the
// divisor are compile-time constants: a division by a variable cost the schedule most of its time, and a loop over
// the run-time layout.axes kept the 2D binning multiplying by strips[1] and strips[2] (both 1) for every particle.
template <int D, int Width>
inline int64_t strip_bin(const StripLayout& layout, const int64_t* base) {
  int64_t bin = base[0] / Width;
  for (int a = 1; a < kCutAxes<D>; ++a) bin = bin * layout.strips[a] + base[a] / Width;
  return bin;
}

// n values left uninitialized, for buffers their owner writes in full before reading: std::vector<T>(n) would zero
// them first on the calling thread, one more pass over memory that the other threads read or wrote last (perf of a
// two-thread 128² forward: that memset of the schedule's order took 1.1% of all samples, 0.14% on one thread).
template <typename T>
class Uninitialized {
 public:
  explicit Uninitialized(int64_t n) : values_(new T[size_t(n)]) {}
  T* data() { return values_.get(); }
  const T* data() const { return values_.get(); }
  T& operator[](int64_t i) { return values_[i]; }
  const T& operator[](int64_t i) const { return values_[i]; }

 private:
  std::unique_ptr<T[]> values_;
};

struct StripSchedule {
  // The binning runs on op_threads() threads (1 inside an op below min_particles_for_threads(), parallel_cpu.h), in
  // one chunk per thread or in chunks of kBinChunk particles, whichever are more.
  static constexpr int64_t kBinChunk = 4096;
  // The parallel binning counts per chunk and bin; fewer chunks where that table would pass this many entries (a
  // 256³ grid has 614,125 bins: one chunk, where a million particles would have made 245 and a 1.2 GB table).
  static constexpr int64_t kMaxCountEntries = int64_t(1) << 20;
  // Phases of fewer particles scatter on the calling thread (a parallel region's wake-up and barrier cost several
  // microseconds, more than scattering a few hundred particles).
  static constexpr int64_t kSerialPhase = 256;

  StripLayout layout;
  std::vector<int64_t> start;  // [layout.bins() + 1] offsets into order
  Uninitialized<int64_t> order;  // [N] particle indices sorted (stably) by bin

  // bin[p]: the bin of particle p's stencil, in [0, layout.bins()) (strip_bin).
  StripSchedule(const int64_t* bin, int64_t n, const StripLayout& strips) : layout(strips), order(n) {
    const int64_t bins = layout.bins();
    start.assign(bins + 1, 0);
    const int64_t most_chunks = std::max<int64_t>(1, kMaxCountEntries / std::max<int64_t>(1, bins));
    const int64_t threads = op_threads();
    const int64_t chunks =
        threads == 1 ? 1 : std::min(std::max(threads, (n + kBinChunk - 1) / kBinChunk), most_chunks);
    const int64_t per_chunk = (n + chunks - 1) / chunks;
    if (chunks == 1) {
      for (int64_t p = 0; p < n; ++p) ++start[bin[p] + 1];
      for (int64_t s = 0; s < bins; ++s) start[s + 1] += start[s];
      std::vector<int64_t> cursor(start.begin(), start.end() - 1);
      for (int64_t p = 0; p < n; ++p) order[cursor[bin[p]]++] = p;
      return;
    }
    // count[c * bins + s]: particles of chunk c in bin s, then the offset of chunk c's first one in order.
    std::vector<int64_t> count(chunks * bins, 0);
    cpu_parallel_for(0, chunks, 1, [&](int64_t begin, int64_t end) {
      for (int64_t c = begin; c < end; ++c) {
        int64_t* cnt = count.data() + c * bins;
        for (int64_t p = c * per_chunk, e = std::min(n, p + per_chunk); p < e; ++p) ++cnt[bin[p]];
      }
    });
    int64_t offset = 0;
    for (int64_t s = 0; s < bins; ++s) {
      start[s] = offset;
      for (int64_t c = 0; c < chunks; ++c) {
        const int64_t k = count[c * bins + s];
        count[c * bins + s] = offset;
        offset += k;
      }
    }
    start[bins] = offset;
    cpu_parallel_for(0, chunks, 1, [&](int64_t begin, int64_t end) {
      for (int64_t c = begin; c < end; ++c) {
        int64_t* cursor = count.data() + c * bins;
        for (int64_t p = c * per_chunk, e = std::min(n, p + per_chunk); p < e; ++p) order[cursor[bin[p]]++] = p;
      }
    });
  }

  // fn(p) scatters particle p; called once per particle.
  template <typename Fn>
  void for_each(const Fn& fn, TraceSite site = TraceSite::here()) const {
    for_each_bin([&](const int64_t* ps, int64_t count) {
      for (int64_t i = 0; i < count; ++i) fn(ps[i]);
    }, site);
  }

  // fn(ps, count) scatters the particles ps[0..count) in that order, 1 <= count <= Block: a bin's particles in
  // consecutive blocks of Block (the last one part-filled), for kernels that work on a block at a time.
  template <int Block, typename Fn>
  void for_each_block(const Fn& fn, TraceSite site = TraceSite::here()) const {
    for_each_bin([&](const int64_t* ps, int64_t count) {
      for (int64_t i = 0; i < count; i += Block) fn(ps + i, int(std::min<int64_t>(Block, count - i)));
    }, site);
  }

 private:
  // Cuts a phase's bins (in bin order) into `tasks` contiguous runs of about equal particle counts: run t ends at
  // the bin boundary nearest to (t + 1) / tasks of the phase's `total` particles; task t's bins are
  // bins[bounds[t]..bounds[t + 1]). Contiguous runs keep a thread's bins side by side in the grid, in the same core's
  // cache for the grid update and the next pass: dealing the bins largest first balanced better and measured slower
  // on two threads (32³: 3.76 against 2.06 ms a step forward+backward, scripts/strip_balance.py for the balance).
  // Until session 10 a run took bins until it held its share, which could leave 99% of a phase of three strips on
  // one thread (a body's middle strips are its largest).
  void runs(const std::vector<int64_t>& bins, int64_t tasks, int64_t total, std::vector<int64_t>& bounds) const {
    const int64_t count = int64_t(bins.size());
    bounds.assign(tasks + 1, count);
    bounds[0] = 0;
    int64_t before = 0, t = 1;
    for (int64_t k = 0; k < count && t < tasks; ++k) {
      const int64_t size = start[bins[k] + 1] - start[bins[k]];
      // Cut t goes before bin k where t * total / tasks is nearer to `before` than to `before + size`.
      while (t < tasks && (2 * before + size) * tasks >= 2 * t * total) bounds[t++] = k;
      before += size;
    }
  }

  // fn(ps, count) once per non-empty bin, with its particles in order; the phases and threads as described above.
  template <typename Fn>
  void for_each_bin(const Fn& fn, TraceSite site) const {
    std::vector<int64_t> bins, bounds;
    const int64_t* n = layout.strips;
    for (int phase = 0; phase < (1 << layout.axes); ++phase) {
      // This phase's bins: i_a % 2 == parity[a] along each cut axis, in bin order.
      int64_t parity[3] = {0, 0, 0}, step[3] = {1, 1, 1};
      for (int a = 0; a < layout.axes; ++a) {
        parity[a] = (phase >> (layout.axes - 1 - a)) & 1;
        step[a] = 2;
      }
      bins.clear();
      int64_t total = 0;
      for (int64_t i0 = parity[0]; i0 < n[0]; i0 += step[0]) {
        for (int64_t i1 = parity[1]; i1 < n[1]; i1 += step[1]) {
          for (int64_t i2 = parity[2]; i2 < n[2]; i2 += step[2]) {
            const int64_t b = (i0 * n[1] + i1) * n[2] + i2;
            if (start[b + 1] == start[b]) continue;
            bins.push_back(b);
            total += start[b + 1] - start[b];
          }
        }
      }
      const int64_t count = int64_t(bins.size());
      if (count == 0) continue;
      // A small phase runs on the calling thread: waking the other threads costs more than its work.
      const int64_t tasks = total < kSerialPhase ? 1 : std::min<int64_t>(op_threads(), count);
      runs(bins, tasks, total, bounds);
      cpu_parallel_for(0, tasks, 1, [&](int64_t begin, int64_t end) {
        for (int64_t task = begin; task < end; ++task) {
          for (int64_t k = bounds[task]; k < bounds[task + 1]; ++k) {
            const int64_t b = bins[k];  // the task's bins, in bin order
            fn(order.data() + start[b], start[b + 1] - start[b]);
          }
        }
      }, site);
    }
  }
};

struct PlainAdd {
  template <typename T>
  inline void operator()(T* dst, T value) const {
    *dst += value;
  }
};

}  // namespace mpmtorch
