// The CUDA kernels' launch interface: plain parameter structs and one launcher per kernel, no torch types.
//
// The kernels (csrc/cuda/*_kernels.cu) include only the CUDA runtime, c10/cuda/CUDAException.h (for
// C10_CUDA_KERNEL_LAUNCH_CHECK) and the device math; the torch glue (csrc/cuda/*_cuda.cpp, compiled by the host
// compiler) validates arguments, allocates, sorts, launches through these functions and raises errors. The split
// is for build time: every .cu that includes ATen spends ~35 s of nvcc on the ATen headers alone.
//
// Every launcher runs on `stream`, handles n > 0 (the glue returns early on empty input) and checks the launch
// with C10_CUDA_KERNEL_LAUNCH_CHECK(). Sizes and indices are int64. Instantiated for float and double, D = 2
// and 3, Order 2 and 3 (MPMTORCH_CUDA_CONFIGS).
#pragma once

#include <cuda_runtime_api.h>

#include <cstdint>

#include "mpmtorch/bspline.h"
#include "mpmtorch/grid_update.h"
#include "../kernel_io.h"

// X(T, D, Order) for every compiled configuration.
#define MPMTORCH_CUDA_CONFIGS(X) \
  X(float, 2, 2) X(float, 2, 3) X(double, 2, 2) X(double, 2, 3) X(float, 3, 2) X(float, 3, 3) X(double, 3, 2) X(double, 3, 3)

namespace mpmtorch {
namespace cuda {

// Slots of the device int64 error-flag array [kNumFlags]: the lowest index of a particle that failed a check, or n
// when none did (the glue fills it with n before the launches).
enum FlagSlot : int { kFlagOutside = 0, kFlagNonFinite = 1, kFlagMaterial = 2, kNumFlags = 3 };

// Visiting order of a scatter: thread slot i handles particle order[i]; keys[i] is that particle's stencil base
// node (flat), or GridSpec::num_nodes() for a particle outside the grid, so those sort last.
struct SlotOrder {
  const int64_t* keys;   // [N] sorted ascending
  const int64_t* order;  // [N] a permutation of 0..N-1
};

// keys[p] = flat stencil base node of particle p, or num_nodes() (and flags[kFlagOutside]) when outside the grid.
template <typename T, int D, int Order>
void cell_key_launch(const T* x, int64_t n, const GridSpec<T, D>& g, int64_t* keys, int64_t* flags,
                     cudaStream_t stream);

// P2G scatter in sorted order into zero-initialised grid_mass [nodes] and grid_momentum [nodes, D].
template <typename T, int D, int Order>
void p2g_launch(const ParticleInputs<T, D>& in, const SlotOrder& so, const GridSpec<T, D>& g, T dt, T* grid_mass,
                T* grid_momentum, cudaStream_t stream);

// Mass-only scatter into a zero-initialised grid_mass [nodes].
template <typename T, int D, int Order>
void p2g_mass_launch(const T* x, const T* mass, int64_t n, const SlotOrder& so, const GridSpec<T, D>& g,
                     T* grid_mass, cudaStream_t stream);

// VJP of P2G, a gather. order: thread slot -> particle, or nullptr for the identity. accumulate_x adds dL/dx to
// out.x instead of overwriting it. Out-of-grid particles: flags[kFlagOutside], NaN gradients.
template <typename T, int D, int Order>
void p2g_backward_launch(const T* grad_grid_mass, const T* grad_grid_momentum, const ParticleInputs<T, D>& in,
                         const int64_t* order, const GridSpec<T, D>& g, T dt, bool accumulate_x,
                         const P2GGrads<T, D>& out, int64_t* flags, cudaStream_t stream);

// VJP of p2g_mass: gx [N, D], gm [N].
template <typename T, int D, int Order>
void p2g_mass_backward_launch(const T* grad_grid_mass, const T* x, const T* mass, int64_t n, const GridSpec<T, D>& g,
                              T* gx, T* gm, int64_t* flags, cudaStream_t stream);

// G2P gather: v [N, D], C [N, D, D] from grid_v [nodes, D].
template <typename T, int D, int Order>
void g2p_launch(const T* grid_v, const T* x, int64_t n, const GridSpec<T, D>& g, T* v, T* C, int64_t* flags,
                cudaStream_t stream);

// VJP of G2P in sorted order: grad_x [N, D] and the scatter into a zero-initialised grad_grid_v [nodes, D].
template <typename T, int D, int Order>
void g2p_backward_launch(const T* grad_v, const T* grad_C, const T* grid_v, const T* x, int64_t n,
                         const SlotOrder& so, const GridSpec<T, D>& g, T* grad_grid_v, T* grad_x,
                         cudaStream_t stream);

// Kirchhoff stress tau [N, D, D] of F [N, D, D]; undefined cases and bad ids go to flags[kFlagMaterial].
template <typename T, int D>
void stress_launch(const T* F, const T* mu, const T* lam, const int32_t* material, int64_t n, T* tau, int64_t* flags,
                   cudaStream_t stream);

template <typename T, int D>
void stress_backward_launch(const T* grad_tau, const T* F, const T* mu, const T* lam, const int32_t* material,
                            int64_t n, T* gF, T* gmu, T* glam, cudaStream_t stream);

// Grid update of every node: grid_v [nodes, D] from grid_mass [nodes], grid_momentum [nodes, D].
template <typename T, int D>
void grid_update_launch(const GridUpdateParams<T, D>& gp, int64_t nodes, const T* grid_mass, const T* grid_momentum,
                        T* grid_v, cudaStream_t stream);

// VJP of the grid update: grad_grid_mass [nodes], grad_grid_momentum [nodes, D] from grad_grid_v [nodes, D].
template <typename T, int D>
void grid_update_backward_launch(const GridUpdateParams<T, D>& gp, int64_t nodes, const T* grid_mass,
                                 const T* grid_momentum, const T* grad_grid_v, T* grad_grid_mass,
                                 T* grad_grid_momentum, cudaStream_t stream);

// G2P, advection and F update of the substep, over particles in `order`. Non-finite results go to
// flags[kFlagNonFinite], out-of-grid particles to flags[kFlagOutside] (with NaN outputs).
template <typename T, int D, int Order>
void advect_launch(const T* x, const T* F, int64_t n, const int64_t* order, const GridSpec<T, D>& g, T dt,
                   bool clamp, const T* grid_v, const SubstepOutputs<T, D>& out, int64_t* flags, cudaStream_t stream);

// Substep backward through advection, the F update and G2P: gx (G2P and direct parts), gF, and the scatter into a
// zero-initialised grad_grid_v [nodes, D].
template <typename T, int D, int Order>
void substep_g2p_backward_launch(const SubstepGradsIn<T, D>& gin, const T* x, const T* F, int64_t n,
                                 const SlotOrder& so, const GridSpec<T, D>& g, T dt, bool clamp, const T* grid_v,
                                 T* grad_grid_v, T* gx, T* gF, cudaStream_t stream);

}  // namespace cuda
}  // namespace mpmtorch
