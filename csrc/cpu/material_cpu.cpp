// CPU kernels of the built-in material stress op and its backward op (the glue: csrc/glue/material_ops.h).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <atomic>

#include "../glue/material_ops.h"
#include "cpu_backend.h"
#include "mpmtorch/material.h"

namespace mpmtorch {
namespace {

struct CpuMaterial : CpuBackend {
  template <typename T, int D>
  static Status stress(const T* F, const T* mu, const T* lam, const int32_t* material, int64_t n, T* tau) {
    std::atomic<int64_t> first_bad{n};
    at::parallel_for(0, n, 1024, [&](int64_t begin, int64_t end) {
      for (int64_t p = begin; p < end; ++p) {
        Mat<T, D> t = Mat<T, D>::zero();
        const int32_t id = material[p];
        const bool ok = id >= 0 && id < kNumMaterials &&
                        kirchhoff_stress<T>(id, Mat<T, D>::load(F + p * D * D), mu[p], lam[p], t);
        if (!ok) record_first(first_bad, p);
        t.store(tau + p * D * D);
      }
    });
    const int64_t p = first_bad.load();
    if (p == n) return {};
    const bool valid_id = material[p] >= 0 && material[p] < kNumMaterials;
    return valid_id ? Status::at(StatusKind::kUndefinedStress, StatusArg::kF, p)
                    : Status::at(StatusKind::kInvalidMaterial, StatusArg::kMaterial, p);
  }

  template <typename T, int D>
  static Status stress_backward(const T* G, const T* F, const T* mu, const T* lam, const int32_t* material, int64_t n,
                                T* gF, T* gmu, T* glam) {
    at::parallel_for(0, n, 1024, [&](int64_t begin, int64_t end) {
      for (int64_t p = begin; p < end; ++p) {
        Mat<T, D> grad_F;
        kirchhoff_stress_vjp<T>(material[p], Mat<T, D>::load(F + p * D * D), mu[p], lam[p],
                                Mat<T, D>::load(G + p * D * D), grad_F, gmu[p], glam[p]);
        grad_F.store(gF + p * D * D);
      }
    });
    return {};
  }
};

}  // namespace

TORCH_LIBRARY_IMPL(mpmtorch, CPU, m) { MaterialOps<CpuMaterial>::register_impls(m); }

}  // namespace mpmtorch
