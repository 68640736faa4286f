// CPU kernels of the built-in material stress op and its backward op (the glue: csrc/glue/material_ops.h).
#include <ATen/ATen.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>

#include "../glue/material_ops.h"
#include "cpu_backend.h"
#include "stress_lanes.h"
#include "mpmtorch/material.h"

namespace mpmtorch {
namespace {

struct CpuMaterial : CpuBackend {
  // Particles run in blocks of the lane count (stress_lanes.h) where the kernel level has lanes: a block all of
  // fixed-corotated material in lanes, any other block per particle. Blocks are fixed by the particle index, so the
  // results do not depend on the thread count.
  template <typename Block, typename One>
  static void for_each_particle(int64_t n, int lane_count, const Block& block, const One& one) {
    const int64_t blocks = (n + lane_count - 1) / lane_count;
    cpu_parallel_for(0, blocks, std::max<int64_t>(1, 1024 / lane_count), [&](int64_t begin, int64_t end) {
      for (int64_t b = begin; b < end; ++b) {
        const int64_t p0 = b * lane_count;
        const int count = int(std::min<int64_t>(lane_count, n - p0));
        if (!block(p0, count))
          for (int64_t p = p0; p < p0 + count; ++p) one(p);
      }
    });
  }

  template <typename T, int D>
  static int lane_count(int64_t n) {
#if defined(MPMTORCH_CPU_LANES)
    if (stress_lanes_fit<D>(n)) return Lanes<T>::N;
#endif
    return 1;
  }

  template <typename T, int D>
  static Status stress(const T* F, const T* mu, const T* lam, const int32_t* material, int64_t n, T* tau) {
    std::atomic<int64_t> first_bad{n};
    const auto one = [&](int64_t p) {
      Mat<T, D> t = Mat<T, D>::zero();
      const int32_t id = material[p];
      const bool ok = id >= 0 && id < kNumMaterials &&
                      kirchhoff_stress<T>(id, Mat<T, D>::load(F + p * D * D), mu[p], lam[p], t);
      if (!ok) record_first(first_bad, p);
      t.store(tau + p * D * D);
    };
    const int lanes = lane_count<T, D>(n);
    const auto block = [&](int64_t p0, int count) {
#if defined(MPMTORCH_CPU_LANES)
      return lanes > 1 && fixed_corotated_stress_if_uniform<T, D>(material, F, mu, lam, p0, count, tau);
#else
      return false;
#endif
    };
    for_each_particle(n, lanes, block, one);
    const int64_t p = first_bad.load();
    if (p == n) return {};
    const bool valid_id = material[p] >= 0 && material[p] < kNumMaterials;
    return valid_id ? Status::at(StatusKind::kUndefinedStress, StatusArg::kF, p)
                    : Status::at(StatusKind::kInvalidMaterial, StatusArg::kMaterial, p);
  }

  template <typename T, int D>
  static Status stress_backward(const T* G, const T* F, const T* mu, const T* lam, const int32_t* material, int64_t n,
                                T* gF, T* gmu, T* glam) {
    const auto one = [&](int64_t p) {
      Mat<T, D> grad_F;
      kirchhoff_stress_vjp<T>(material[p], Mat<T, D>::load(F + p * D * D), mu[p], lam[p],
                              Mat<T, D>::load(G + p * D * D), grad_F, gmu[p], glam[p]);
      grad_F.store(gF + p * D * D);
    };
    const int lanes = lane_count<T, D>(n);
    const auto block = [&](int64_t p0, int count) {
#if defined(MPMTORCH_CPU_LANES)
      if (lanes > 1 && all_fixed_corotated(material, p0, count)) {
        fixed_corotated_stress_vjp_block<T, D>(G, F, mu, lam, p0, count, gF, gmu, glam);
        return true;
      }
#endif
      return false;
    };
    for_each_particle(n, lanes, block, one);
    return {};
  }
};

}  // namespace

TORCH_LIBRARY_IMPL(mpmtorch, CPU, m) { MaterialOps<CpuMaterial>::register_impls(m); }

}  // namespace mpmtorch
