// The plain pointer structs through which the glue (csrc/glue/) hands an op's tensors to a backend's kernels
// (csrc/cpu/, csrc/cuda/). No torch types: the CUDA kernel files (*.cu) include this without ATen.
#pragma once

#include <cstdint>

namespace mpmtorch {

// Per-particle inputs of P2G, its VJP and the substep; contiguous arrays on the kernel's device.
template <typename T, int D>
struct ParticleInputs {
  const T* x;    // [N, D] positions (world units)
  const T* v;    // [N, D] velocities
  const T* C;    // [N, D, D] APIC affine velocities
  const T* tau;  // [N, D, D] Kirchhoff stress
  const T* m;    // [N] masses
  const T* vol;  // [N] volumes (areas in 2D)
  int64_t n;     // N
};

// The built-in materials of a substep that evaluates its stress from F itself (substep_elastic): per-particle Lame
// parameters and material ids. The substep op reads a stress tensor instead (ParticleInputs::tau).
template <typename T>
struct ElasticInputs {
  const T* mu;               // [N]
  const T* lam;              // [N]
  const int32_t* material;   // [N] built-in material ids (mpmtorch/material.h)
};

// Gradients of the built-in stress w.r.t. its parameters, written by the substep_elastic backward.
template <typename T>
struct ElasticGrads {
  T* mu;   // [N]
  T* lam;  // [N]
};

// Gradients of P2G w.r.t. its particle inputs (outputs of the VJP).
template <typename T, int D>
struct P2GGrads {
  T* x;    // [N, D]
  T* v;    // [N, D]
  T* C;    // [N, D, D]
  T* tau;  // [N, D, D]
  T* m;    // [N]
  T* vol;  // [N]
};

// New particle state of one substep: x' = x + dt v', v', C' from G2P, F' = (I + dt C') F.
template <typename T, int D>
struct SubstepOutputs {
  T* x;  // [N, D]
  T* v;  // [N, D]
  T* C;  // [N, D, D]
  T* F;  // [N, D, D]
};

// dL/dx', dL/dv', dL/dC', dL/dF' flowing into the substep backward.
template <typename T, int D>
struct SubstepGradsIn {
  const T* x;  // [N, D]
  const T* v;  // [N, D]
  const T* C;  // [N, D, D]
  const T* F;  // [N, D, D]
};

}  // namespace mpmtorch
