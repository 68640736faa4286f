// Optional timing of the CPU kernels' parallel regions, per thread, for finding where a multi-thread step's time
// goes (work, waiting at a region's end, serial parts, stalls). Compiled in only by a build with
// MPMTORCH_TRACE_REGIONS=1 (setup.py); otherwise every call below is an empty inline function and costs nothing.
// A traced build writes its events at process exit to the file MPMTORCH_TRACE_FILE names (no file: no events);
// scripts/region_trace.py reads it.
//
// One line per event: `kind thread begin_ns end_ns site`. Kinds: 0 a parallel region as its calling thread saw it
// (also one run on the calling thread alone: a small op, a small scatter phase), 1 one thread's work inside a region,
// 3 a substep op's forward kernel, 4 its backward kernel. site = the function and line that opened the region (it may
// hold spaces: template arguments), or the kernel's name.
#pragma once

#include <cstdint>

#if defined(MPMTORCH_TRACE_REGIONS)
#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <memory>
#endif

namespace mpmtorch {

// Where a parallel loop was called from: the function and line of the call (filled in by default arguments).
struct TraceSite {
  const char* function;
  int line;
  static constexpr TraceSite here(const char* function = __builtin_FUNCTION(), int line = __builtin_LINE()) {
    return {function, line};
  }
};

namespace trace {

enum Kind : int { kRegion = 0, kThreadWork = 1, kForward = 3, kBackward = 4 };

#if defined(MPMTORCH_TRACE_REGIONS)
inline int64_t now_ns() {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(std::chrono::steady_clock::now().time_since_epoch())
      .count();
}

// Events go to a fixed array (no allocation while tracing); past its end they are dropped and counted.
class Log {
 public:
  static constexpr int64_t kCapacity = int64_t(1) << 22;
  Log() : path_(std::getenv("MPMTORCH_TRACE_FILE")) {
    if (path_ != nullptr && *path_ != '\0') events_.reset(new Event[kCapacity]);
  }
  ~Log() {
    if (!events_) return;
    FILE* f = std::fopen(path_, "w");
    if (f == nullptr) {
      std::fprintf(stderr, "mpmtorch: could not write the region trace to MPMTORCH_TRACE_FILE=%s\n", path_);
      return;
    }
    const int64_t n = std::min(next_.load(), kCapacity);
    for (int64_t i = 0; i < n; ++i) {
      const Event& e = events_[i];
      std::fprintf(f, "%d %d %lld %lld %s:%d\n", e.kind, e.thread, static_cast<long long>(e.begin),
                   static_cast<long long>(e.end), e.site.function, e.site.line);
    }
    if (next_.load() > kCapacity)
      std::fprintf(stderr, "mpmtorch: region trace full, %lld events dropped\n",
                   static_cast<long long>(next_.load() - kCapacity));
    std::fclose(f);
  }
  bool on() const { return static_cast<bool>(events_); }
  void add(Kind kind, TraceSite site, int64_t begin, int64_t end) {
    const int64_t i = next_.fetch_add(1, std::memory_order_relaxed);
    if (i < kCapacity) events_[i] = {kind, static_cast<int>(at::get_thread_num()), begin, end, site};
  }

 private:
  struct Event {
    int kind, thread;
    int64_t begin, end;
    TraceSite site;
  };
  const char* path_;
  std::unique_ptr<Event[]> events_;
  std::atomic<int64_t> next_{0};
};

inline Log& log() {
  static Log instance;
  return instance;
}
inline bool on() { return log().on(); }
inline int64_t start() { return on() ? now_ns() : 0; }
inline void add(Kind kind, TraceSite site, int64_t begin) {
  if (on()) log().add(kind, site, begin, now_ns());
}
#else
inline bool on() { return false; }
inline int64_t start() { return 0; }
inline void add(Kind, TraceSite, int64_t) {}
#endif

// Records [construction, destruction) as one event of `kind` (a kernel call).
class Span {
 public:
  Span(Kind kind, const char* name) : kind_(kind), site_{name, 0}, begin_(start()) {}
  ~Span() { add(kind_, site_, begin_); }
  Span(const Span&) = delete;
  Span& operator=(const Span&) = delete;

 private:
  Kind kind_;
  TraceSite site_;
  int64_t begin_;
};

}  // namespace trace
}  // namespace mpmtorch
