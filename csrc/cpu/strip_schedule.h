// Deterministic parallel scatter on the CPU.
//
// Particles are binned by the strip of grid rows (axis 0) their stencil starts in; a strip is kWidth rows tall, so
// the stencils of strips s and s + 2 never touch the same node. Even strips run in parallel, then odd strips; inside
// a strip particles run sequentially in index order. Each node therefore receives its contributions in an order
// fixed by the input alone: same input -> same bits, whatever torch.get_num_threads() is.
//
// Which thread runs which strip does not change any bits, so the strips of a phase are dealt to the threads in
// contiguous runs of about equal particle counts (not of equal strip counts: a body covers a few strips of the grid).
// The binning itself is a stable counting sort, run in fixed chunks of particles in parallel for large inputs; its
// result does not depend on the chunking.
#pragma once

#include <algorithm>
#include <cstdint>
#include <type_traits>
#include <vector>

#include "parallel_cpu.h"

namespace mpmtorch {

struct StripSchedule {
  // Inputs below 2 * kBinChunk particles are binned on the calling thread.
  static constexpr int64_t kBinChunk = 4096;
  // Phases of fewer particles scatter on the calling thread (a parallel region's wake-up and barrier cost several
  // microseconds, more than scattering a few hundred particles).
  static constexpr int64_t kSerialPhase = 256;

  int64_t num_strips = 0;
  std::vector<int64_t> start;  // [num_strips + 1] offsets into order
  std::vector<int64_t> order;  // [N] particle indices sorted (stably) by strip

  // base_row[p]: first stencil row of particle p, in [0, res0). The strip height (the stencil width) is a
  // compile-time constant, std::integral_constant<int, kWidth>: the binning divides every particle's row by it,
  // twice, and a division by a variable cost the schedule most of its time.
  template <typename StripHeight>
  StripSchedule(const int64_t* base_row, int64_t n, int64_t res0, StripHeight) {
    constexpr int64_t strip_height = StripHeight::value;
    num_strips = (res0 + strip_height - 1) / strip_height;
    start.assign(num_strips + 1, 0);
    order.resize(n);
    const int64_t chunks = n < 2 * kBinChunk ? 1 : (n + kBinChunk - 1) / kBinChunk;
    if (chunks == 1) {
      for (int64_t p = 0; p < n; ++p) ++start[base_row[p] / strip_height + 1];
      for (int64_t s = 0; s < num_strips; ++s) start[s + 1] += start[s];
      std::vector<int64_t> cursor(start.begin(), start.end() - 1);
      for (int64_t p = 0; p < n; ++p) order[cursor[base_row[p] / strip_height]++] = p;
      return;
    }
    // count[c * num_strips + s]: particles of chunk c in strip s, then the offset of chunk c's first one in order.
    std::vector<int64_t> count(chunks * num_strips, 0);
    cpu_parallel_for(0, chunks, 1, [&](int64_t begin, int64_t end) {
      for (int64_t c = begin; c < end; ++c) {
        int64_t* cnt = count.data() + c * num_strips;
        for (int64_t p = c * kBinChunk, e = std::min(n, p + kBinChunk); p < e; ++p) ++cnt[base_row[p] / strip_height];
      }
    });
    int64_t offset = 0;
    for (int64_t s = 0; s < num_strips; ++s) {
      start[s] = offset;
      for (int64_t c = 0; c < chunks; ++c) {
        const int64_t k = count[c * num_strips + s];
        count[c * num_strips + s] = offset;
        offset += k;
      }
    }
    start[num_strips] = offset;
    cpu_parallel_for(0, chunks, 1, [&](int64_t begin, int64_t end) {
      for (int64_t c = begin; c < end; ++c) {
        int64_t* cursor = count.data() + c * num_strips;
        for (int64_t p = c * kBinChunk, e = std::min(n, p + kBinChunk); p < e; ++p)
          order[cursor[base_row[p] / strip_height]++] = p;
      }
    });
  }

  // fn(p) scatters particle p; called once per particle.
  template <typename Fn>
  void for_each(const Fn& fn) const {
    for_each_strip([&](const int64_t* ps, int64_t count) {
      for (int64_t i = 0; i < count; ++i) fn(ps[i]);
    });
  }

  // fn(ps, count) scatters the particles ps[0..count) in that order, 1 <= count <= Block: a strip's particles in
  // consecutive blocks of Block (the last one part-filled), for kernels that work on a block at a time.
  template <int Block, typename Fn>
  void for_each_block(const Fn& fn) const {
    for_each_strip([&](const int64_t* ps, int64_t count) {
      for (int64_t i = 0; i < count; i += Block) fn(ps + i, int(std::min<int64_t>(Block, count - i)));
    });
  }

 private:
  // fn(ps, count) once per non-empty strip, with its particles in order; the phases and threads as described above.
  template <typename Fn>
  void for_each_strip(const Fn& fn) const {
    std::vector<int64_t> bounds;
    for (int64_t phase = 0; phase < 2; ++phase) {
      const int64_t count = (num_strips - phase + 1) / 2;  // strips 2k + phase, k in [0, count)
      if (count == 0) continue;
      int64_t total = 0;
      for (int64_t k = 0; k < count; ++k) total += start[2 * k + phase + 1] - start[2 * k + phase];
      // A small phase runs on the calling thread: waking the other threads costs more than its work.
      const int64_t tasks = total < kSerialPhase ? 1 : std::min<int64_t>(op_threads(), count);
      // Task t runs strips k in [bounds[t], bounds[t + 1]): the first k whose preceding particles reach t / tasks of
      // the phase's particles.
      bounds.assign(tasks + 1, count);
      bounds[0] = 0;
      int64_t before = 0, t = 1;
      for (int64_t k = 0; k < count && t < tasks; ++k) {
        while (t < tasks && before * tasks >= t * total) bounds[t++] = k;
        before += start[2 * k + phase + 1] - start[2 * k + phase];
      }
      cpu_parallel_for(0, tasks, 1, [&](int64_t begin, int64_t end) {
        for (int64_t task = begin; task < end; ++task) {
          for (int64_t k = bounds[task]; k < bounds[task + 1]; ++k) {
            const int64_t s = 2 * k + phase;
            if (start[s + 1] > start[s]) fn(order.data() + start[s], start[s + 1] - start[s]);
          }
        }
      });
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
