// The CPU backend policy of the glue (csrc/glue/): no device guard, kernels run inline on the calling thread with
// cpu_parallel_for (parallel_cpu.h), and return their Status directly.
#pragma once

#include <ATen/ATen.h>
#include <ATen/EmptyTensor.h>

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
  // An uninitialised contiguous tensor shaped like t (contiguous, as the glue's checks require of every input),
  // straight from the CPU allocator: at::empty_like goes through the dispatcher, 2,950 instructions a call against
  // 1,700 here, and a forward step allocates 4 outputs, a backward step 7 or 8 (callgrind, the 50-particle scene:
  // the forward op 49.4k -> 44.4k instructions a step).
  static at::Tensor empty_like(const at::Tensor& t) {
    return at::detail::empty_cpu(t.sizes(), t.scalar_type(), /*pin_memory=*/false, c10::nullopt);
  }
};

// Lowers `slot` to p (the first failing particle wins, whatever the thread schedule).
inline void record_first(std::atomic<int64_t>& slot, int64_t p) {
  int64_t cur = slot.load();
  while (p < cur && !slot.compare_exchange_weak(cur, p)) {
  }
}

}  // namespace mpmtorch
