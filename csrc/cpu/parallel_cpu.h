// How the CPU kernels use threads: at::parallel_for, except inside an op too small for threads to pay.
#pragma once

#include <ATen/Parallel.h>

#include <cstdint>
#include <cstdlib>

#include "region_trace.h"

namespace mpmtorch {

// An op over fewer particles than this runs all its loops on the calling thread, whatever torch.get_num_threads()
// says. A step opens about a dozen parallel regions (strip phases, grid update, gathers, their VJPs), each waking the
// other threads and waiting at a barrier. Measured on 2 cores (README, Threads): two threads gained nothing on the
// 32² and 48² disks (284 and 648 particles) and 1.23x on the 64² one (1,160); on a busy machine, where a barrier
// waits for a descheduled thread, a small op is the one that loses most. The loops give the same bits on one thread
// as on many. MPMTORCH_MIN_PARTICLES_FOR_THREADS=<n>, read once per process, sets it (0: threads for every op).
constexpr int64_t kMinParticlesForThreads = 1024;

inline int64_t min_particles_for_threads() {
  static const int64_t value = [] {
    const char* text = std::getenv("MPMTORCH_MIN_PARTICLES_FOR_THREADS");
    if (text == nullptr || *text == '\0') return kMinParticlesForThreads;
    char* end = nullptr;
    const long long n = std::strtoll(text, &end, 10);
    return (*end == '\0' && n >= 0) ? int64_t(n) : kMinParticlesForThreads;  // not a count: the default
  }();
  return value;
}

namespace detail {
inline bool& serial_op() {
  thread_local bool serial = false;
  return serial;
}
}  // namespace detail

// at::parallel_for, or f(begin, end) on this thread inside an op too small for threads (SerialBelow). `site` names
// the region in a traced build (region_trace.h).
template <typename F>
inline void cpu_parallel_for(int64_t begin, int64_t end, int64_t grain, const F& f,
                             TraceSite site = TraceSite::here()) {
  const auto run = [&](const auto& body) {
    if (!detail::serial_op()) {
      at::parallel_for(begin, end, grain, body);
    } else if (begin < end) {
      body(begin, end);
    }
  };
  if (!trace::on()) {
    run(f);
    return;
  }
  const int64_t region = trace::start();
  run([&](int64_t b, int64_t e) {
    const int64_t work = trace::start();
    f(b, e);
    trace::add(trace::kThreadWork, site, work);
  });
  trace::add(trace::kRegion, site, region);
}

// The threads an op's loops may use: 1 inside a small op, else torch's intra-op thread count.
inline int64_t op_threads() { return detail::serial_op() ? 1 : at::get_num_threads(); }

// While alive, an op over fewer than min_particles_for_threads() `particles` runs its loops on the calling thread.
class SerialBelow {
 public:
  explicit SerialBelow(int64_t particles) : previous_(detail::serial_op()) {
    detail::serial_op() = previous_ || particles < min_particles_for_threads();
  }
  ~SerialBelow() { detail::serial_op() = previous_; }
  SerialBelow(const SerialBelow&) = delete;
  SerialBelow& operator=(const SerialBelow&) = delete;

 private:
  bool previous_;
};

}  // namespace mpmtorch
