// CUDA kernels of the fused substep beyond the transfers (transfer_kernels.cu): the grid update and its VJP, the
// G2P + advection + F update pass, and the backward pass through advection, the F update and G2P.
// The substep visits particles in the order of its one sort by cell (csrc/cuda/substep_cuda.cpp): the scatter
// needs it, and in the gathers it puts neighbouring threads on neighbouring nodes.
#include <c10/cuda/CUDAException.h>

#include "kernels.h"
#include "mpmtorch/advect.h"
#include "mpmtorch/grid_update.h"
#include "mpmtorch/transfer.h"
#include "warp_scatter.cuh"

namespace mpmtorch {
namespace cuda {
namespace {

template <typename T, int D>
__global__ void __launch_bounds__(kThreads)
    grid_update_cuda_kernel(GridUpdateParams<T, D> gp, int64_t nodes, const T* __restrict__ grid_mass,
                            const T* __restrict__ grid_mom, T* __restrict__ grid_v) {
  const int64_t stride = int64_t(gridDim.x) * blockDim.x;
  for (int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; i < nodes; i += stride)
    grid_update_node(gp, i, grid_mass[i], Vec<T, D>::load(grid_mom + i * D)).store(grid_v + i * D);
}

template <typename T, int D>
__global__ void __launch_bounds__(kThreads)
    grid_update_backward_cuda_kernel(GridUpdateParams<T, D> gp, int64_t nodes, const T* __restrict__ grid_mass,
                                     const T* __restrict__ grid_mom, const T* __restrict__ grad_grid_v,
                                     T* __restrict__ grad_grid_mass, T* __restrict__ grad_grid_mom) {
  const int64_t stride = int64_t(gridDim.x) * blockDim.x;
  for (int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; i < nodes; i += stride) {
    T gmass;
    Vec<T, D> gmom;
    grid_update_node_vjp(gp, i, grid_mass[i], Vec<T, D>::load(grid_mom + i * D), Vec<T, D>::load(grad_grid_v + i * D),
                         gmass, gmom);
    grad_grid_mass[i] = gmass;
    gmom.store(grad_grid_mom + i * D);
  }
}

template <typename T, int D, int Order>
__global__ void __launch_bounds__(kThreads)
    advect_cuda_kernel(const T* __restrict__ x, const T* __restrict__ F, int64_t n, const int64_t* __restrict__ order,
                       GridSpec<T, D> g, T dt, bool clamp, const T* __restrict__ grid_v, SubstepOutputs<T, D> out,
                       int64_t* __restrict__ flags) {
  const T dinv = inertia_inv<T, D, Order>(g);
  const ClampBox<T, D, Order> box(g);
  const int64_t stride = int64_t(gridDim.x) * blockDim.x;
  for (int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; i < n; i += stride) {
    const int64_t p = order[i];
    const Vec<T, D> xp0 = Vec<T, D>::load(x + p * D);
    Stencil<T, D, Order> st;
    if (!st.build(xp0, g)) {
      record_first(flags + kFlagOutside, p);
      const T nan = quiet_nan<T>();
      for (int a = 0; a < D; ++a) {
        out.x[p * D + a] = nan;
        out.v[p * D + a] = nan;
        for (int b = 0; b < D; ++b) {
          out.C[(p * D + a) * D + b] = nan;
          out.F[(p * D + a) * D + b] = nan;
        }
      }
      continue;
    }
    Vec<T, D> vp;
    Mat<T, D> Cp;
    g2p_particle(st, g, dinv, grid_v, vp, Cp);
    bool inside[D];
    const Vec<T, D> xp = advect_position(xp0, vp, dt, clamp, box, inside);
    const Mat<T, D> Fp = update_deformation(Mat<T, D>::load(F + p * D * D), Cp, dt);
    if (!(all_finite(vp) && all_finite(Cp) && all_finite(Fp))) record_first(flags + kFlagNonFinite, p);
    xp.store(out.x + p * D);
    vp.store(out.v + p * D);
    Cp.store(out.C + p * D * D);
    Fp.store(out.F + p * D * D);
  }
}

// Through advection and the F update to dL/dv', dL/dC' (per particle), then through G2P: dL/dx (direct + G2P part,
// into gx), dL/dF (into gF), and dL/dv_i (the warp-aggregated scatter into grad_grid_v). Same calls as
// substep_backward_kernel in csrc/cpu/substep_cpu.cpp, fused into one pass.
template <typename T, int D, int Order>
__global__ void __launch_bounds__(kThreads)
    substep_g2p_backward_cuda_kernel(SubstepGradsIn<T, D> gin, const T* __restrict__ x, const T* __restrict__ F,
                                     int64_t n, SlotOrder so, GridSpec<T, D> g, T dt, bool clamp,
                                     const T* __restrict__ grid_v, T* __restrict__ grad_grid_v, T* __restrict__ gx,
                                     T* __restrict__ gF) {
  const T dinv = inertia_inv<T, D, Order>(g);
  const ClampBox<T, D, Order> box(g);
  const int64_t stride = int64_t(gridDim.x) * blockDim.x;
  for (int64_t i0 = int64_t(blockIdx.x) * blockDim.x; i0 < n; i0 += stride) {
    const ScatterSlot<T, D, Order> slot(x, n, so, g, i0 + threadIdx.x);
    const int64_t p = slot.p;
    Vec<T, D> gx_dir = Vec<T, D>::zero(), gvp = Vec<T, D>::zero();
    Mat<T, D> gCp = Mat<T, D>::zero();
    if (slot.valid) {
      const Vec<T, D> xp = Vec<T, D>::load(x + p * D);
      Vec<T, D> vp;
      Mat<T, D> Cp;
      g2p_particle(slot.s, g, dinv, grid_v, vp, Cp);
      bool inside[D];
      advect_position(xp, vp, dt, clamp, box, inside);
      for (int a = 0; a < D; ++a) {
        gx_dir[a] = inside[a] ? gin.x[p * D + a] : T(0);
        gvp[a] = gin.v[p * D + a] + dt * gx_dir[a];
      }
      gCp = Mat<T, D>::load(gin.C + p * D * D);
      Mat<T, D> grad_F;
      update_deformation_vjp(Mat<T, D>::load(F + p * D * D), Cp, dt, Mat<T, D>::load(gin.F + p * D * D), gCp,
                             grad_F);
      grad_F.store(gF + p * D * D);
    }
    const WarpSegmentAdd<T> add(slot.valid, slot.key);
    Vec<T, D> gx_g2p;
    // want_x only where valid: an inactive lane must not read grid_v through its dummy stencil.
    g2p_particle_vjp(slot.s, g, dinv, grid_v, gvp, gCp, grad_grid_v, gx_g2p, true, slot.valid, add);
    if (slot.valid) {
      for (int a = 0; a < D; ++a) gx[p * D + a] = gx_dir[a] + gx_g2p[a];
    } else if (slot.in_range) {
      for (int a = 0; a < D; ++a) gx[p * D + a] = quiet_nan<T>();
      for (int a = 0; a < D * D; ++a) gF[p * D * D + a] = quiet_nan<T>();
    }
  }
}

}  // namespace

template <typename T, int D>
void grid_update_launch(const GridUpdateParams<T, D>& gp, int64_t nodes, const T* grid_mass, const T* grid_momentum,
                        T* grid_v, cudaStream_t stream) {
  grid_update_cuda_kernel<T, D><<<blocks_for(nodes), kThreads, 0, stream>>>(gp, nodes, grid_mass, grid_momentum,
                                                                            grid_v);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename T, int D>
void grid_update_backward_launch(const GridUpdateParams<T, D>& gp, int64_t nodes, const T* grid_mass,
                                 const T* grid_momentum, const T* grad_grid_v, T* grad_grid_mass,
                                 T* grad_grid_momentum, cudaStream_t stream) {
  grid_update_backward_cuda_kernel<T, D><<<blocks_for(nodes), kThreads, 0, stream>>>(
      gp, nodes, grid_mass, grid_momentum, grad_grid_v, grad_grid_mass, grad_grid_momentum);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename T, int D, int Order>
void advect_launch(const T* x, const T* F, int64_t n, const int64_t* order, const GridSpec<T, D>& g, T dt,
                   bool clamp, const T* grid_v, const SubstepOutputs<T, D>& out, int64_t* flags, cudaStream_t stream) {
  advect_cuda_kernel<T, D, Order><<<blocks_for(n), kThreads, 0, stream>>>(x, F, n, order, g, dt, clamp, grid_v, out,
                                                                           flags);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename T, int D, int Order>
void substep_g2p_backward_launch(const SubstepGradsIn<T, D>& gin, const T* x, const T* F, int64_t n,
                                 const SlotOrder& so, const GridSpec<T, D>& g, T dt, bool clamp, const T* grid_v,
                                 T* grad_grid_v, T* gx, T* gF, cudaStream_t stream) {
  substep_g2p_backward_cuda_kernel<T, D, Order><<<blocks_for(n), kThreads, 0, stream>>>(
      gin, x, F, n, so, g, dt, clamp, grid_v, grad_grid_v, gx, gF);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

#define MPMTORCH_INSTANTIATE_SUBSTEP(T, D, O)                                                                        \
  template void advect_launch<T, D, O>(const T*, const T*, int64_t, const int64_t*, const GridSpec<T, D>&, T, bool,  \
                                       const T*, const SubstepOutputs<T, D>&, int64_t*, cudaStream_t);               \
  template void substep_g2p_backward_launch<T, D, O>(const SubstepGradsIn<T, D>&, const T*, const T*, int64_t,       \
                                                     const SlotOrder&, const GridSpec<T, D>&, T, bool, const T*, T*, \
                                                     T*, T*, cudaStream_t);
MPMTORCH_CUDA_CONFIGS(MPMTORCH_INSTANTIATE_SUBSTEP)
#undef MPMTORCH_INSTANTIATE_SUBSTEP

#define MPMTORCH_INSTANTIATE_GRID_UPDATE(T, D)                                                                   \
  template void grid_update_launch<T, D>(const GridUpdateParams<T, D>&, int64_t, const T*, const T*, T*,          \
                                         cudaStream_t);                                                           \
  template void grid_update_backward_launch<T, D>(const GridUpdateParams<T, D>&, int64_t, const T*, const T*,     \
                                                  const T*, T*, T*, cudaStream_t);
MPMTORCH_INSTANTIATE_GRID_UPDATE(float, 2)
MPMTORCH_INSTANTIATE_GRID_UPDATE(double, 2)
MPMTORCH_INSTANTIATE_GRID_UPDATE(float, 3)
MPMTORCH_INSTANTIATE_GRID_UPDATE(double, 3)
#undef MPMTORCH_INSTANTIATE_GRID_UPDATE

}  // namespace cuda
}  // namespace mpmtorch
