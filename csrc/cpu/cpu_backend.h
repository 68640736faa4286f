// The CPU backend policy of the glue (csrc/glue/): no device guard, kernels run inline on the calling thread with
// cpu_parallel_for (parallel_cpu.h), and return their Status directly.
#pragma once

#include <ATen/ATen.h>

#include <atomic>
#include <cstdint>

#include "../op_status.h"
#include "parallel_cpu.h"

namespace mpmtorch {

struct CpuBackend {
  // The glue takes one per op, from its particle tensor (x, or F for the material ops): rows = particles.
  using Guard = SerialBelow;
  static Guard guard(const at::Tensor& particles) { return Guard(particles.dim() > 0 ? particles.size(0) : 0); }
  // Every CPU kernel writes each element of its per-particle outputs (gradients included), so the glue allocates
  // them without zeroing: a 128^2 step's backward zeroed ~0.3 MB it then overwrote.
  static constexpr bool kWritesEveryOutput = true;
};

// Lowers `slot` to p (the first failing particle wins, whatever the thread schedule).
inline void record_first(std::atomic<int64_t>& slot, int64_t p) {
  int64_t cur = slot.load();
  while (p < cur && !slot.compare_exchange_weak(cur, p)) {
  }
}

}  // namespace mpmtorch
