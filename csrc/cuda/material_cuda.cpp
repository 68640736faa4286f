// CUDA backend of the built-in material stress op and its backward op: launches of material_kernels.cu behind the
// glue of csrc/glue/material_ops.h.
#include <ATen/ATen.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAFunctions.h>
#include <torch/library.h>

#include "../glue/material_ops.h"
#include "cuda_backend.h"
#include "mpmtorch/material.h"

namespace mpmtorch {
namespace cuda {
namespace {

struct CudaMaterial : CudaBackend {
  template <typename T, int D>
  static Status stress(const T* F, const T* mu, const T* lam, const int32_t* material, int64_t n, T* tau) {
    const auto opts = at::TensorOptions().device(at::kCUDA, c10::cuda::current_device());
    auto flags = at::full({kNumFlags}, n, opts.dtype(at::kLong));
    stress_launch<T, D>(F, mu, lam, material, n, tau, flags.data_ptr<int64_t>(), current_stream());
    if (c10::cuda::currentStreamCaptureStatusMayInitCtx() != c10::cuda::CaptureStatus::None) return {};
    const int64_t p = flags.cpu().data_ptr<int64_t>()[kFlagMaterial];
    if (p >= n) return {};
    int32_t id = 0;
    C10_CUDA_CHECK(cudaMemcpyAsync(&id, material + p, sizeof(int32_t), cudaMemcpyDeviceToHost, current_stream()));
    C10_CUDA_CHECK(cudaStreamSynchronize(current_stream()));
    return id >= 0 && id < kNumMaterials ? Status::at(StatusKind::kUndefinedStress, StatusArg::kF, p)
                                         : Status::at(StatusKind::kInvalidMaterial, StatusArg::kMaterial, p);
  }

  template <typename T, int D>
  static Status stress_backward(const T* G, const T* F, const T* mu, const T* lam, const int32_t* material, int64_t n,
                                T* gF, T* gmu, T* glam) {
    stress_backward_launch<T, D>(G, F, mu, lam, material, n, gF, gmu, glam, current_stream());
    return {};
  }
};

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(mpmtorch, CUDA, m) { MaterialOps<cuda::CudaMaterial>::register_impls(m); }

}  // namespace mpmtorch
