// CUDA kernels of the built-in material stress and its VJP (mpmtorch/material.h), one thread per particle.
// No atomics: these results are deterministic.
#include <c10/cuda/CUDAException.h>

#include "kernels.h"
#include "mpmtorch/material.h"
#include "warp_scatter.cuh"

namespace mpmtorch {
namespace cuda {
namespace {

template <typename T, int D>
__global__ void __launch_bounds__(kThreads)
    stress_cuda_kernel(const T* __restrict__ F, const T* __restrict__ mu, const T* __restrict__ lam,
                       const int32_t* __restrict__ material, int64_t n, T* __restrict__ tau,
                       int64_t* __restrict__ flags) {
  const int64_t stride = int64_t(gridDim.x) * blockDim.x;
  for (int64_t p = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; p < n; p += stride) {
    Mat<T, D> t = Mat<T, D>::zero();
    const int32_t id = material[p];
    const bool ok = id >= 0 && id < kNumMaterials &&
                    kirchhoff_stress<T>(id, Mat<T, D>::load(F + p * D * D), mu[p], lam[p], t);
    if (!ok) record_first(flags + kFlagMaterial, p);
    t.store(tau + p * D * D);
  }
}

template <typename T, int D>
__global__ void __launch_bounds__(kThreads)
    stress_backward_cuda_kernel(const T* __restrict__ G, const T* __restrict__ F, const T* __restrict__ mu,
                                const T* __restrict__ lam, const int32_t* __restrict__ material, int64_t n,
                                T* __restrict__ gF, T* __restrict__ gmu, T* __restrict__ glam) {
  const int64_t stride = int64_t(gridDim.x) * blockDim.x;
  for (int64_t p = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; p < n; p += stride) {
    Mat<T, D> grad_F;
    T grad_mu, grad_lam;
    kirchhoff_stress_vjp<T>(material[p], Mat<T, D>::load(F + p * D * D), mu[p], lam[p],
                            Mat<T, D>::load(G + p * D * D), grad_F, grad_mu, grad_lam);
    grad_F.store(gF + p * D * D);
    gmu[p] = grad_mu;
    glam[p] = grad_lam;
  }
}

}  // namespace

template <typename T, int D>
void stress_launch(const T* F, const T* mu, const T* lam, const int32_t* material, int64_t n, T* tau, int64_t* flags,
                   cudaStream_t stream) {
  stress_cuda_kernel<T, D><<<blocks_for(n), kThreads, 0, stream>>>(F, mu, lam, material, n, tau, flags);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename T, int D>
void stress_backward_launch(const T* grad_tau, const T* F, const T* mu, const T* lam, const int32_t* material,
                            int64_t n, T* gF, T* gmu, T* glam, cudaStream_t stream) {
  stress_backward_cuda_kernel<T, D><<<blocks_for(n), kThreads, 0, stream>>>(grad_tau, F, mu, lam, material, n, gF,
                                                                             gmu, glam);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

#define MPM_INSTANTIATE_STRESS(T, D)                                                                          \
  template void stress_launch<T, D>(const T*, const T*, const T*, const int32_t*, int64_t, T*, int64_t*,         \
                                    cudaStream_t);                                                               \
  template void stress_backward_launch<T, D>(const T*, const T*, const T*, const T*, const int32_t*, int64_t, T*, \
                                             T*, T*, cudaStream_t);
MPM_INSTANTIATE_STRESS(float, 2)
MPM_INSTANTIATE_STRESS(double, 2)
MPM_INSTANTIATE_STRESS(float, 3)
MPM_INSTANTIATE_STRESS(double, 3)
#undef MPM_INSTANTIATE_STRESS

}  // namespace cuda
}  // namespace mpmtorch
