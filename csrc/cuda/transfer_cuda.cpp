// CUDA backend of the transfer ops (p2g, g2p, p2g_mass and their backward ops): launches of the kernels of
// transfer_kernels.cu behind the glue of csrc/glue/transfer_ops.h (the same checks and statuses as the CPU).
// GPU scatter results are not bit-reproducible, in float32 or float64 (atomics; csrc/cuda/warp_scatter.cuh).
#include <ATen/ATen.h>
#include <torch/library.h>

#include "../glue/transfer_ops.h"
#include "cuda_backend.h"

namespace mpmtorch {
namespace cuda {
namespace {

struct CudaTransfer : CudaBackend {
  template <typename T, int D, int Order>
  static Status p2g(const at::Tensor& x, const ParticleInputs<T, D>& in, const GridSpec<T, D>& g, T dt, T* grid_mass,
                    T* grid_momentum) {
    at::Tensor flags = make_flags(x, in.n);
    const CellOrder cells = sort_by_cell<T, D, Order>(x, g, flags);
    p2g_launch<T, D, Order>(in, cells.slots(), g, dt, grid_mass, grid_momentum, current_stream());
    return read_status(flags, x);
  }

  template <typename T, int D, int Order>
  static Status p2g_backward(const at::Tensor& x, const ParticleInputs<T, D>& in, const GridSpec<T, D>& g, T dt,
                             const T* ggm, const T* ggp, const P2GGrads<T, D>& out) {
    at::Tensor flags = make_flags(x, in.n);
    p2g_backward_launch<T, D, Order>(ggm, ggp, in, /*order=*/nullptr, g, dt, /*accumulate_x=*/false, out,
                                     flags.data_ptr<int64_t>(), current_stream());
    return read_status(flags, x);
  }

  template <typename T, int D, int Order>
  static Status g2p(const at::Tensor& x, const T* grid_v, const GridSpec<T, D>& g, T* v, T* C) {
    at::Tensor flags = make_flags(x, x.size(0));
    g2p_launch<T, D, Order>(grid_v, x.data_ptr<T>(), x.size(0), g, v, C, flags.data_ptr<int64_t>(),
                            current_stream());
    return read_status(flags, x);
  }

  template <typename T, int D, int Order>
  static Status g2p_backward(const at::Tensor& x, const T* gv, const T* gC, const T* grid_v, const GridSpec<T, D>& g,
                             T* grad_grid_v, T* grad_x) {
    at::Tensor flags = make_flags(x, x.size(0));
    const CellOrder cells = sort_by_cell<T, D, Order>(x, g, flags);
    g2p_backward_launch<T, D, Order>(gv, gC, grid_v, x.data_ptr<T>(), x.size(0), cells.slots(), g, grad_grid_v,
                                     grad_x, current_stream());
    return read_status(flags, x);
  }

  template <typename T, int D, int Order>
  static Status p2g_mass(const at::Tensor& x, const T* mass, const GridSpec<T, D>& g, T* grid_mass) {
    at::Tensor flags = make_flags(x, x.size(0));
    const CellOrder cells = sort_by_cell<T, D, Order>(x, g, flags);
    p2g_mass_launch<T, D, Order>(x.data_ptr<T>(), mass, x.size(0), cells.slots(), g, grid_mass, current_stream());
    return read_status(flags, x);
  }

  template <typename T, int D, int Order>
  static Status p2g_mass_backward(const at::Tensor& x, const T* ggm, const T* mass, const GridSpec<T, D>& g, T* gx,
                                  T* gm) {
    at::Tensor flags = make_flags(x, x.size(0));
    p2g_mass_backward_launch<T, D, Order>(ggm, x.data_ptr<T>(), mass, x.size(0), g, gx, gm,
                                          flags.data_ptr<int64_t>(), current_stream());
    return read_status(flags, x);
  }
};

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(mpmtorch, CUDA, m) { TransferOps<cuda::CudaTransfer>::register_impls(m); }

}  // namespace mpmtorch
