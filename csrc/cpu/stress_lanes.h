// The built-in fixed-corotated stress and its VJP for a block of consecutive particles in SIMD lanes (lanes.h), for
// the stress op and its backward (material_cpu.cpp); and the test that a block is all of that material, which the
// fused substep (substep_cpu.cpp) shares. The other materials, and blocks that mix them, run per particle.
#pragma once

#include <cstdint>

#include "lanes.h"
#include "mpmtorch/material.h"

namespace mpmtorch {

// Whether the particles ps[0..count) are all of fixed-corotated material (the block's stress then runs in lanes).
inline bool all_fixed_corotated(const int32_t* material, const int64_t* ps, int count) {
  bool all = true;
  for (int l = 0; l < count; ++l) all = all && material[ps[l]] == kFixedCorotated;
  return all;
}

// The same for the consecutive particles p0 .. p0 + count - 1.
inline bool all_fixed_corotated(const int32_t* material, int64_t p0, int count) {
  bool all = true;
  for (int l = 0; l < count; ++l) all = all && material[p0 + l] == kFixedCorotated;
  return all;
}

#if defined(MPMTORCH_CPU_LANES)

// Where the stress op's lanes index [n, D, D] arrays with int32 (lanes.h's gathers).
template <int D>
bool stress_lanes_fit(int64_t n) {
  return n * D * D < INT32_MAX;
}

// tau of particles p0 .. p0 + count - 1 (1 <= count <= the lane count), all fixed-corotated. A part-filled block
// repeats its last particle in the unused lanes and stores nothing from them.
template <typename T, int D>
void fixed_corotated_stress_block(const T* F, const T* mu, const T* lam, int64_t p0, int count, T* tau) {
  using L = Lanes<T>;
  const LaneIndex<T> particle = LaneIndex<T>::iota(p0, p0 + count - 1);
  const Mat<L, D> t = fixed_corotated_stress(gather_mat<D>(F, particle), L::gather(mu, particle),
                                             L::gather(lam, particle));
  for (int l = 0; l < count; ++l)
    for (int e = 0; e < D * D; ++e) tau[(p0 + l) * D * D + e] = t.m[e / D][e % D].v[l];
}

// The stress of the block p0 .. p0 + count - 1 in lanes where its particles are all fixed-corotated (returns true);
// false, writing nothing, otherwise (the caller then evaluates them one at a time). The stress op and the fused
// substep's stress pass both take their blocks through it.
template <typename T, int D>
bool fixed_corotated_stress_if_uniform(const int32_t* material, const T* F, const T* mu, const T* lam, int64_t p0,
                                       int count, T* tau) {
  if (!all_fixed_corotated(material, p0, count)) return false;
  fixed_corotated_stress_block<T, D>(F, mu, lam, p0, count, tau);
  return true;
}

// dL/dF, dL/dmu, dL/dlam of the same block given G = dL/dtau.
template <typename T, int D>
void fixed_corotated_stress_vjp_block(const T* G, const T* F, const T* mu, const T* lam, int64_t p0, int count, T* gF,
                                      T* gmu, T* glam) {
  using L = Lanes<T>;
  const LaneIndex<T> particle = LaneIndex<T>::iota(p0, p0 + count - 1);
  Mat<L, D> grad_F;
  L grad_mu, grad_lam;
  fixed_corotated_stress_vjp(gather_mat<D>(F, particle), L::gather(mu, particle), L::gather(lam, particle),
                             gather_mat<D>(G, particle), grad_F, grad_mu, grad_lam);
  for (int l = 0; l < count; ++l) {
    const int64_t p = p0 + l;
    for (int e = 0; e < D * D; ++e) gF[p * D * D + e] = grad_F.m[e / D][e % D].v[l];
    gmu[p] = grad_mu.v[l];
    glam[p] = grad_lam.v[l];
  }
}

#endif  // MPMTORCH_CPU_LANES

}  // namespace mpmtorch
