// SIMD lanes for the CPU kernels: one value per particle of a block of 8 (float) or 4 (double) particles, in one
// AVX2 register (16 / 8 in an AVX-512 register where the level targets AVX-512: avx512, native on such a CPU). Lanes<T> has the arithmetic of a scalar T, so the shared device templates written as straight-line
// code (Vec, Mat, matmul, update_deformation, BSpline<Order>::weights, the 2D fixed-corotated stress and its VJP)
// compile for a whole block as they are; what needs lanes of its own (gathers, floor, sqrt, comparisons and
// mpm_select) is here.
//
// Compiled only where the compiler targets AVX2 and FMA (the avx2 / avx512 / native kernel levels, setup.py); the
// baseline level has no MPMTORCH_CPU_LANES and keeps the scalar loops, as does a MPMTORCH_IDENTICAL_LEVELS=1 build
// (setup.py), whose levels promise the baseline's bits. Every lane does the same operations in the same order, so a
// particle's result does not depend on which lane or block it falls in (thread-count determinism).
#pragma once

#if defined(__AVX2__) && defined(__FMA__) && !defined(MPMTORCH_IDENTICAL_LEVELS)
#define MPMTORCH_CPU_LANES 1

#include <immintrin.h>

#include <cstdint>

#include "mpmtorch/common.h"

namespace mpmtorch {

template <typename T>
struct LaneRegs;
#if defined(__AVX512F__) && defined(__AVX512DQ__)
// The avx512 / native levels on CPUs with AVX-512: 16 floats or 8 doubles per register.
template <>
struct LaneRegs<float> {
  static constexpr int kWidth = 16;
  using Value = __m512;
  using Mask = int32_t __attribute__((vector_size(64)));
  using Index = int32_t __attribute__((vector_size(64)));
  static Value set1(float s) { return _mm512_set1_ps(s); }
  static Value floor(Value a) { return _mm512_roundscale_ps(a, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC); }
  static Value sqrt(Value a) { return _mm512_sqrt_ps(a); }
  static Value gather(const float* base, Index i) { return _mm512_i32gather_ps((__m512i)i, base, 4); }
  static int bits(Mask m) { return int(_mm512_movepi32_mask((__m512i)m)); }
  static Value load(const float* p) { return _mm512_loadu_ps(p); }
  static void store(float* p, Value a) { _mm512_storeu_ps(p, a); }
};
template <>
struct LaneRegs<double> {
  static constexpr int kWidth = 8;
  using Value = __m512d;
  using Mask = int64_t __attribute__((vector_size(64)));
  using Index = int32_t __attribute__((vector_size(32)));
  static Value set1(double s) { return _mm512_set1_pd(s); }
  static Value floor(Value a) { return _mm512_roundscale_pd(a, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC); }
  static Value sqrt(Value a) { return _mm512_sqrt_pd(a); }
  static Value gather(const double* base, Index i) { return _mm512_i32gather_pd((__m256i)i, base, 8); }
  static int bits(Mask m) { return int(_mm512_movepi64_mask((__m512i)m)); }
  static Value load(const double* p) { return _mm512_loadu_pd(p); }
  static void store(double* p, Value a) { _mm512_storeu_pd(p, a); }
};
#else
template <>
struct LaneRegs<float> {
  static constexpr int kWidth = 8;
  using Value = __m256;                                     // 8 floats
  using Mask = int32_t __attribute__((vector_size(32)));    // what comparing two Value gives
  using Index = int32_t __attribute__((vector_size(32)));   // 8 int32
  static Value set1(float s) { return _mm256_set1_ps(s); }
  static Value floor(Value a) { return _mm256_floor_ps(a); }
  static Value sqrt(Value a) { return _mm256_sqrt_ps(a); }
  static Value gather(const float* base, Index i) { return _mm256_i32gather_ps(base, (__m256i)i, 4); }
  static int bits(Mask m) { return _mm256_movemask_ps((__m256)m); }
  static Value load(const float* p) { return _mm256_loadu_ps(p); }
  static void store(float* p, Value a) { _mm256_storeu_ps(p, a); }
};
template <>
struct LaneRegs<double> {
  static constexpr int kWidth = 4;
  using Value = __m256d;                                    // 4 doubles
  using Mask = int64_t __attribute__((vector_size(32)));
  using Index = int32_t __attribute__((vector_size(16)));   // 4 int32
  static Value set1(double s) { return _mm256_set1_pd(s); }
  static Value floor(Value a) { return _mm256_floor_pd(a); }
  static Value sqrt(Value a) { return _mm256_sqrt_pd(a); }
  static Value gather(const double* base, Index i) { return _mm256_i32gather_pd(base, (__m128i)i, 8); }
  static int bits(Mask m) { return _mm256_movemask_pd((__m256d)m); }
  static Value load(const double* p) { return _mm256_loadu_pd(p); }
  static void store(double* p, Value a) { _mm256_storeu_pd(p, a); }
};
#endif

// int32 per lane: the flat indices a gather reads. Callers keep them below 2^31 (lanes_fit).
template <typename T>
struct LaneIndex {
  using R = LaneRegs<T>;
  static constexpr int N = R::kWidth;
  using Reg = typename R::Index;
  Reg i;
  // first, first + 1, ..., each capped at `last`
  static LaneIndex iota(int64_t first, int64_t last) {
    LaneIndex r;
    for (int l = 0; l < N; ++l) r.i[l] = int32_t(first + l < last ? first + l : last);
    return r;
  }
  // ps[0..count) (1 <= count <= N), the last one repeated in the lanes past count
  static LaneIndex of(const int64_t* ps, int count) {
    LaneIndex r;
    for (int l = 0; l < N; ++l) r.i[l] = int32_t(ps[l < count ? l : count - 1]);
    return r;
  }
  friend LaneIndex operator+(LaneIndex a, int32_t b) { return {a.i + b}; }
  friend LaneIndex operator*(LaneIndex a, int32_t b) { return {a.i * b}; }
  friend LaneIndex operator+(LaneIndex a, LaneIndex b) { return {a.i + b.i}; }
};

template <typename T>
struct LaneMask {
  typename LaneRegs<T>::Mask m;
  friend LaneMask operator&(LaneMask a, LaneMask b) { return {a.m & b.m}; }
  friend LaneMask operator|(LaneMask a, LaneMask b) { return {a.m | b.m}; }
  friend LaneMask operator!(LaneMask a) { return {~a.m}; }
  // bit l set where lane l is true
  int bits() const { return LaneRegs<T>::bits(m); }
};

template <typename T>
struct Lanes {
  using R = LaneRegs<T>;
  static constexpr int N = R::kWidth;
  typename R::Value v;

  Lanes() = default;
  Lanes(T s) : v(R::set1(s)) {}  // NOLINT: implicit, so T(0.5) * a and Vec<Lanes<T>, D>::zero() compile as for T
  explicit Lanes(typename R::Value a) : v(a) {}

  static Lanes gather(const T* base, LaneIndex<T> i) { return Lanes(R::gather(base, i.i)); }
  void store(T* p) const { R::store(p, v); }

  friend Lanes operator+(Lanes a, Lanes b) { return Lanes(a.v + b.v); }
  friend Lanes operator-(Lanes a, Lanes b) { return Lanes(a.v - b.v); }
  friend Lanes operator*(Lanes a, Lanes b) { return Lanes(a.v * b.v); }
  friend Lanes operator/(Lanes a, Lanes b) { return Lanes(a.v / b.v); }
  friend Lanes operator-(Lanes a) { return Lanes(-a.v); }
  Lanes& operator+=(Lanes b) { v = v + b.v; return *this; }
  Lanes& operator-=(Lanes b) { v = v - b.v; return *this; }
  Lanes& operator*=(Lanes b) { v = v * b.v; return *this; }
  friend LaneMask<T> operator<(Lanes a, Lanes b) { return {a.v < b.v}; }
  friend LaneMask<T> operator>(Lanes a, Lanes b) { return {a.v > b.v}; }
  friend LaneMask<T> operator==(Lanes a, Lanes b) { return {a.v == b.v}; }
  friend LaneMask<T> operator!=(Lanes a, Lanes b) { return {a.v != b.v}; }
  friend LaneMask<T> operator<=(Lanes a, Lanes b) { return {a.v <= b.v}; }
};

// Row `particle` of an [n, D] / [n, D, D] array, per lane.
template <int D, typename T>
MPM_HOST_DEVICE Vec<Lanes<T>, D> gather_vec(const T* a, LaneIndex<T> particle) {
  Vec<Lanes<T>, D> r;
  for (int c = 0; c < D; ++c) r[c] = Lanes<T>::gather(a, particle * D + c);
  return r;
}
template <int D, typename T>
MPM_HOST_DEVICE Mat<Lanes<T>, D> gather_mat(const T* a, LaneIndex<T> particle) {
  Mat<Lanes<T>, D> r;
  for (int c = 0; c < D; ++c)
    for (int d = 0; d < D; ++d) r.m[c][d] = Lanes<T>::gather(a, particle * (D * D) + (c * D + d));
  return r;
}

template <typename T>
struct ScalarOf<Lanes<T>> {
  using type = T;
};

template <typename T>
MPM_HOST_DEVICE Lanes<T> mpm_sqrt(Lanes<T> a) {
  return Lanes<T>(LaneRegs<T>::sqrt(a.v));
}
template <typename T>
MPM_HOST_DEVICE Lanes<T> mpm_select(LaneMask<T> m, Lanes<T> a, Lanes<T> b) {
  return Lanes<T>(m.m ? a.v : b.v);
}
// |a|: the sign bit cleared.
template <typename T>
MPM_HOST_DEVICE Lanes<T> mpm_abs(Lanes<T> a) {
  using Bits = typename LaneRegs<T>::Mask;  // the register's bits as integers
  const Bits sign = (Bits)Lanes<T>(-T(0)).v;
  return Lanes<T>((typename LaneRegs<T>::Value)((Bits)a.v & ~sign));
}
template <typename T>
MPM_HOST_DEVICE bool mpm_any(LaneMask<T> m) {
  return m.bits() != 0;
}
template <typename T>
MPM_HOST_DEVICE Lanes<T> mpm_floor(Lanes<T> a) {
  return Lanes<T>(LaneRegs<T>::floor(a.v));
}
// A whole-number value per lane (floor's result) as the int32 index part it is.
template <typename T>
MPM_HOST_DEVICE LaneIndex<T> whole_to_index(Lanes<T> a) {
  return {__builtin_convertvector(a.v, typename LaneRegs<T>::Index)};
}
// Finite lanes: x - x is 0 for finite x, NaN for inf and NaN.
template <typename T>
MPM_HOST_DEVICE LaneMask<T> finite(Lanes<T> a) {
  return (a - a) == Lanes<T>(T(0));
}
template <typename T, int D>
MPM_HOST_DEVICE LaneMask<T> finite(const Vec<Lanes<T>, D>& a) {
  LaneMask<T> ok = finite(a[0]);
  for (int i = 1; i < D; ++i) ok = ok & finite(a[i]);
  return ok;
}
template <typename T, int D>
MPM_HOST_DEVICE LaneMask<T> finite(const Mat<Lanes<T>, D>& A) {
  LaneMask<T> ok = finite(A.m[0][0]);
  for (int i = 0; i < D; ++i)
    for (int j = 0; j < D; ++j) ok = ok & finite(A.m[i][j]);
  return ok;
}

}  // namespace mpmtorch

#endif  // AVX2 and FMA, not an identical-levels build
