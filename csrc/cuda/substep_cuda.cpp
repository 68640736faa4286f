// CUDA backend of the fused substep op (P2G -> grid update -> G2P -> advection and F update) and its backward op:
// launches of transfer_kernels.cu and substep_kernels.cu behind the glue of csrc/glue/substep_ops.h. The backward
// recomputes the grid from the saved particle state.
//
// One sort by cell per call serves every particle pass. Launches per forward call: key, sort, P2G, grid update,
// G2P + advect, then one flag read (a host sync); per backward call: key, sort, P2G, grid update, G2P VJP, grid
// update VJP, P2G VJP, one flag read. GPU results are not bit-reproducible (atomics; warp_scatter.cuh).
#include <ATen/ATen.h>
#include <torch/library.h>

#include "../glue/substep_ops.h"
#include "cuda_backend.h"
#include "mpmtorch/grid_update.h"

namespace mpmtorch {
namespace cuda {
namespace {

// Scratch grids of one substep: P2G into mass and momentum, then the grid update into velocity.
struct Grids {
  at::Tensor mass;      // [nodes]
  at::Tensor momentum;  // [nodes, D]
  at::Tensor velocity;  // [nodes, D]
};

struct CudaSubstep : CudaBackend {
  // substep_elastic runs the stress op's kernel, then the substep's (csrc/glue/substep_ops.h).
  static constexpr bool kFusedStress = false;
  template <typename T, int D, int Order>
  static Grids build_grid(const at::Tensor& x, const ParticleInputs<T, D>& in, const CellOrder& cells,
                          const GridSpec<T, D>& g, const GridUpdateParams<T, D>& gp, T dt) {
    const int64_t nodes = g.num_nodes();
    Grids grids{at::zeros({nodes}, x.options()), at::zeros({nodes, D}, x.options()),
                at::empty({nodes, D}, x.options())};
    p2g_launch<T, D, Order>(in, cells.slots(), g, dt, grids.mass.data_ptr<T>(), grids.momentum.data_ptr<T>(),
                            current_stream());
    grid_update_launch<T, D>(gp, nodes, grids.mass.data_ptr<T>(), grids.momentum.data_ptr<T>(),
                             grids.velocity.data_ptr<T>(), current_stream());
    return grids;
  }

  template <typename T, int D, int Order>
  static Status substep(const at::Tensor& x, const ParticleInputs<T, D>& in, const T* F, const GridSpec<T, D>& g,
                        const GridUpdateParams<T, D>& gp, T dt, bool clamp, const SubstepOutputs<T, D>& out) {
    at::Tensor flags = make_flags(x, in.n);
    const CellOrder cells = sort_by_cell<T, D, Order>(x, g, flags);
    const Grids grids = build_grid<T, D, Order>(x, in, cells, g, gp, dt);
    advect_launch<T, D, Order>(in.x, F, in.n, cells.order.data_ptr<int64_t>(), g, dt, clamp,
                               grids.velocity.data_ptr<T>(), out, flags.data_ptr<int64_t>(), current_stream());
    return read_status(flags, x);
  }

  template <typename T, int D, int Order>
  static Status substep_backward(const at::Tensor& x, const ParticleInputs<T, D>& in, const T* F,
                                 const GridSpec<T, D>& g, const GridUpdateParams<T, D>& gp, T dt, bool clamp,
                                 const SubstepGradsIn<T, D>& gin, const T* /*v_new*/, const T* /*C_new*/,
                                 const P2GGrads<T, D>& out, T* gF) {
    // The CPU backward reads the forward's v', C' instead of recomputing G2P; the GPU kernel still recomputes them
    // in its fused pass (same values). Reading them is a measured follow-up on a GPU.
    const int64_t nodes = g.num_nodes();
    at::Tensor flags = make_flags(x, in.n);
    const CellOrder cells = sort_by_cell<T, D, Order>(x, g, flags);
    const Grids grids = build_grid<T, D, Order>(x, in, cells, g, gp, dt);
    auto grad_grid_v = at::zeros({nodes, D}, x.options());
    substep_g2p_backward_launch<T, D, Order>(gin, in.x, F, in.n, cells.slots(), g, dt, clamp,
                                             grids.velocity.data_ptr<T>(), grad_grid_v.data_ptr<T>(), out.x, gF,
                                             current_stream());
    auto grad_grid_mass = at::empty({nodes}, x.options());
    auto grad_grid_mom = at::empty({nodes, D}, x.options());
    grid_update_backward_launch<T, D>(gp, nodes, grids.mass.data_ptr<T>(), grids.momentum.data_ptr<T>(),
                                      grad_grid_v.data_ptr<T>(), grad_grid_mass.data_ptr<T>(),
                                      grad_grid_mom.data_ptr<T>(), current_stream());
    p2g_backward_launch<T, D, Order>(grad_grid_mass.data_ptr<T>(), grad_grid_mom.data_ptr<T>(), in,
                                     cells.order.data_ptr<int64_t>(), g, dt, /*accumulate_x=*/true, out,
                                     flags.data_ptr<int64_t>(), current_stream());
    return read_status(flags, x);
  }
};

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(mpmtorch, CUDA, m) { SubstepOps<cuda::CudaSubstep>::register_impls(m); }

}  // namespace mpmtorch
