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

// A 3D block's rotation as its stress evaluated it (closest_rotation_3d's R and K^+), kept for the stress VJP of the
// same block, which then does not decompose F again: the decomposition is most of a 3D fixed-corotated stress. Kept
// value-major, `values[e * stride + p]` for the kValues values e of particle p (stride: the particle count rounded up
// to whole blocks), so a block's lanes are one load per value; a part-filled block stores its unused lanes too (the
// last particle repeated), and every lane the VJP loads is written. K^+ is symmetric: its upper triangle is kept.
template <typename T>
struct KeptRotations {
  static constexpr int kValues = 9 + 6;  // R, the upper triangle of K^+
  T* values = nullptr;
  int64_t stride = 0;

  void store(int64_t p0, const Mat<Lanes<T>, 3>& R, const Mat<Lanes<T>, 3>& K_inv) const {
    for (int e = 0; e < 9; ++e) R.m[e / 3][e % 3].store(values + e * stride + p0);
    int e = 9;
    for (int i = 0; i < 3; ++i)
      for (int j = i; j < 3; ++j) K_inv.m[i][j].store(values + (e++) * stride + p0);
  }
  void load(int64_t p0, Mat<Lanes<T>, 3>& R, Mat<Lanes<T>, 3>& K_inv) const {
    using Regs = LaneRegs<T>;
    for (int e = 0; e < 9; ++e) R.m[e / 3][e % 3] = Lanes<T>(Regs::load(values + e * stride + p0));
    int e = 9;
    for (int i = 0; i < 3; ++i)
      for (int j = i; j < 3; ++j) {
        K_inv.m[i][j] = Lanes<T>(Regs::load(values + (e++) * stride + p0));
        K_inv.m[j][i] = K_inv.m[i][j];
      }
  }
  // Values a buffer of n particles needs.
  static int64_t size(int64_t n) { return kValues * padded(n); }
  static int64_t padded(int64_t n) { return (n + Lanes<T>::N - 1) / Lanes<T>::N * Lanes<T>::N; }
};

// tau of particles p0 .. p0 + count - 1 (1 <= count <= the lane count), all fixed-corotated. A part-filled block
// repeats its last particle in the unused lanes and stores nothing from them to tau. In 3D, `kept` (where given)
// receives the block's rotation.
template <typename T, int D>
void fixed_corotated_stress_block(const T* F, const T* mu, const T* lam, int64_t p0, int count, T* tau,
                                  const KeptRotations<T>* kept = nullptr) {
  using L = Lanes<T>;
  const LaneIndex<T> particle = LaneIndex<T>::iota(p0, p0 + count - 1);
  const Mat<L, D> Fp = gather_mat<D>(F, particle);
  const L mup = L::gather(mu, particle), lamp = L::gather(lam, particle);
  Mat<L, D> t;
  if constexpr (D == 3) {
    if (kept != nullptr) {
      Mat<L, 3> R, K_inv;
      t = fixed_corotated_stress_3d(Fp, mup, lamp, R, K_inv);
      kept->store(p0, R, K_inv);
    } else {
      t = fixed_corotated_stress_3d(Fp, mup, lamp);  // K^+ unused, so the compiler drops its computation
    }
  } else {
    t = fixed_corotated_stress(Fp, mup, lamp);
  }
  for (int l = 0; l < count; ++l)
    for (int e = 0; e < D * D; ++e) tau[(p0 + l) * D * D + e] = t.m[e / D][e % D].v[l];
}

// The stress of the block p0 .. p0 + count - 1 in lanes where its particles are all fixed-corotated (returns true);
// false, writing nothing, otherwise (the caller then evaluates them one at a time). The stress op and the fused
// substep's stress pass both take their blocks through it.
template <typename T, int D>
bool fixed_corotated_stress_if_uniform(const int32_t* material, const T* F, const T* mu, const T* lam, int64_t p0,
                                       int count, T* tau, const KeptRotations<T>* kept = nullptr) {
  if (!all_fixed_corotated(material, p0, count)) return false;
  fixed_corotated_stress_block<T, D>(F, mu, lam, p0, count, tau, kept);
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
