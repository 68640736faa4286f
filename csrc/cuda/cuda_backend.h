// The CUDA backend policy of the glue (csrc/glue/), compiled by the host compiler: device guard and current stream,
// the device status flags, and the sort of particles by cell that the scatters need.
//
// Status: a kernel cannot throw. Kernels skip an out-of-grid particle (never an out-of-bounds access), write NaN
// into its per-particle outputs, and atomicMin its index into a device int64 flag; each op copies the flags to the
// host once, after its last launch, and returns them as a Status that the glue raises. That copy synchronizes the
// host with the stream once per op, and a synchronizing copy is illegal while the stream is being captured into a
// CUDA graph, so `read_status` skips it while the current stream is capturing. Inside a captured graph,
// out-of-grid particles then add nothing to the grids and get NaN per-particle outputs (NaN positions after a
// substep), and the status is raised by the first op outside capture that reads those positions.
#pragma once

#include <ATen/ATen.h>
#include <c10/cuda/CUDAGraphsC10Utils.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>

#include <tuple>

#include "../kernel_args.h"
#include "kernels.h"

namespace mpmtorch {
namespace cuda {

// The same stream as at::cuda::getCurrentCUDAStream() (ATen re-exports this c10 function); the c10 header spares
// this file ATen/cuda/CUDAContext.h and the cuBLAS/cuSPARSE headers it pulls in.
inline cudaStream_t current_stream() { return c10::cuda::getCurrentCUDAStream().stream(); }

// Particles sorted by stencil base node. keys: [N] sorted keys (int64), order: [N] particle of each sorted slot.
struct CellOrder {
  at::Tensor keys;
  at::Tensor order;
  SlotOrder slots() const { return {keys.data_ptr<int64_t>(), order.data_ptr<int64_t>()}; }
};

struct CudaBackend {
  // Device guard for the op's tensors, all on the device of `t` (the glue's argument checks enforce that).
  // Returned through C++17 guaranteed copy elision: the guard itself cannot be moved.
  static c10::cuda::CUDAGuard guard(const at::Tensor& t) { return c10::cuda::CUDAGuard(t.device()); }
  // The CUDA kernels skip out-of-grid particles and scatter with atomics: their outputs start from zeros.
  static constexpr bool kWritesEveryOutput = false;
  static at::Tensor empty_like(const at::Tensor& t) { return at::empty_like(t); }

  // The device flag array [kNumFlags], every slot n ("no failure").
  static at::Tensor make_flags(const at::Tensor& like, int64_t n) {
    return at::full({kNumFlags}, n, like.options().dtype(at::kLong));
  }

  // The flags as a Status (one host sync), or no failure while the current stream is being captured. An
  // out-of-grid particle with a non-finite position is reported as such (x is read on the error path only).
  static Status read_status(const at::Tensor& flags, const at::Tensor& x) {
    if (c10::cuda::currentStreamCaptureStatusMayInitCtx() != c10::cuda::CaptureStatus::None) return {};
    const at::Tensor host = flags.cpu();
    const int64_t* f = host.data_ptr<int64_t>();
    const int64_t n = x.size(0);
    if (f[kFlagOutside] < n) {
      const int64_t p = f[kFlagOutside];
      const bool finite = x[p].isfinite().all().item<bool>();
      return Status::at(finite ? StatusKind::kOutOfGrid : StatusKind::kNonFiniteInput, StatusArg::kX, p);
    }
    if (f[kFlagNonFinite] < n) return Status::at(StatusKind::kNonFiniteOutput, StatusArg::kNone, f[kFlagNonFinite]);
    if (f[kFlagMaterial] < n) return Status::at(StatusKind::kUndefinedStress, StatusArg::kF, f[kFlagMaterial]);
    return {};
  }

  template <typename T, int D, int Order>
  static CellOrder sort_by_cell(const at::Tensor& x, const GridSpec<T, D>& g, at::Tensor& flags) {
    const int64_t n = x.size(0);
    at::Tensor keys = at::empty({n}, x.options().dtype(at::kLong));
    cell_key_launch<T, D, Order>(x.data_ptr<T>(), n, g, keys.data_ptr<int64_t>(), flags.data_ptr<int64_t>(),
                                 current_stream());
    // Stable: within a warp segment a node's contributions are summed in particle-index order.
    auto sorted = at::sort(keys, /*stable=*/true, /*dim=*/0, /*descending=*/false);
    return {std::get<0>(sorted), std::get<1>(sorted)};
  }
};

}  // namespace cuda
}  // namespace mpmtorch
