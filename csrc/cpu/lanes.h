// SIMD lanes for the CPU kernels: one value per particle of a block of 8 (float) or 4 (double) particles, in one
// AVX2 register (16 / 8 in an AVX-512 register where the level targets AVX-512: avx512, native on such a CPU). Lanes<T> has the arithmetic of a scalar T, so the shared device templates written as straight-line
// code (Vec, Mat, matmul, update_deformation, BSpline<Order>::weights, the 2D and 3D fixed-corotated stress and its
// VJP, the 3D closest rotation of rotation3.h) compile for a whole block as they are; what needs lanes of its own
// (gathers, rows loaded whole, floor, sqrt, abs, comparisons, and mpm_select / mpm_any on masks) is here.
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
#include <cstdlib>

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
  // >= 0 where the lanes are the N consecutive rows first_row .. first_row + N - 1 (a full block of particles in
  // index order): gather_vec / gather_mat / Lanes::gather then load them whole and transpose (gather_rows). Any
  // arithmetic on the index drops it.
  int64_t first_row = -1;
  // first, first + 1, ..., each capped at `last`
  static LaneIndex iota(int64_t first, int64_t last) {
    LaneIndex r;
    for (int l = 0; l < N; ++l) r.i[l] = int32_t(first + l < last ? first + l : last);
    if (last - first >= N - 1) r.first_row = first;
    return r;
  }
  // ps[0..count) (1 <= count <= N), the last one repeated in the lanes past count
  static LaneIndex of(const int64_t* ps, int count) {
    LaneIndex r;
    bool consecutive = count == N;
    for (int l = 0; l < N; ++l) {
      r.i[l] = int32_t(ps[l < count ? l : count - 1]);
      consecutive = consecutive && ps[l < count ? l : count - 1] == ps[0] + l;
    }
    if (consecutive) r.first_row = ps[0];
    return r;
  }
  friend LaneIndex operator+(LaneIndex a, int32_t b) { return {a.i + b}; }
  friend LaneIndex operator*(LaneIndex a, int32_t b) { return {a.i * b}; }
  friend LaneIndex operator+(LaneIndex a, LaneIndex b) { return {a.i + b.i}; }
};

// Rows of K values: out[k] lane l = a[l * K + k], l < N, for the K the shuffles below are written for (a row of an
// [n, 2] / [n, 2, 2] array of a 2D scene); gathers elsewhere. AVX2 registers only (the 512-bit levels gather).
template <typename T, int K>
struct RowShuffle {
  static constexpr bool kHas = false;
};
#if !(defined(__AVX512F__) && defined(__AVX512DQ__))
template <>
struct RowShuffle<double, 2> {
  static constexpr bool kHas = true;
  static void load(const double* a, __m256d out[2]) {
    const __m256d r0 = _mm256_loadu_pd(a), r1 = _mm256_loadu_pd(a + 4);  // (x0 y0 x1 y1), (x2 y2 x3 y3)
    out[0] = _mm256_permute4x64_pd(_mm256_unpacklo_pd(r0, r1), 0xD8);    // (x0 x2 x1 x3) -> (x0 x1 x2 x3)
    out[1] = _mm256_permute4x64_pd(_mm256_unpackhi_pd(r0, r1), 0xD8);
  }
};
template <>
struct RowShuffle<double, 4> {
  static constexpr bool kHas = true;
  static void load(const double* a, __m256d out[4]) {  // a 4 x 4 transpose
    const __m256d r0 = _mm256_loadu_pd(a), r1 = _mm256_loadu_pd(a + 4), r2 = _mm256_loadu_pd(a + 8),
                  r3 = _mm256_loadu_pd(a + 12);
    const __m256d t0 = _mm256_unpacklo_pd(r0, r1), t1 = _mm256_unpackhi_pd(r0, r1);  // (r0_0 r1_0 r0_2 r1_2), ...
    const __m256d t2 = _mm256_unpacklo_pd(r2, r3), t3 = _mm256_unpackhi_pd(r2, r3);
    out[0] = _mm256_permute2f128_pd(t0, t2, 0x20);
    out[1] = _mm256_permute2f128_pd(t1, t3, 0x20);
    out[2] = _mm256_permute2f128_pd(t0, t2, 0x31);
    out[3] = _mm256_permute2f128_pd(t1, t3, 0x31);
  }
};
template <>
struct RowShuffle<float, 2> {
  static constexpr bool kHas = true;
  static void load(const float* a, __m256 out[2]) {
    const __m256 r0 = _mm256_loadu_ps(a), r1 = _mm256_loadu_ps(a + 8);  // rows 0-3, rows 4-7
    // (x0 x1 x4 x5 | x2 x3 x6 x7): the 64-bit pairs reordered 0 2 1 3
    const __m256 x = _mm256_shuffle_ps(r0, r1, _MM_SHUFFLE(2, 0, 2, 0));
    const __m256 y = _mm256_shuffle_ps(r0, r1, _MM_SHUFFLE(3, 1, 3, 1));
    out[0] = _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(x), 0xD8));
    out[1] = _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(y), 0xD8));
  }
};
template <>
struct RowShuffle<float, 4> {
  static constexpr bool kHas = true;
  static void load(const float* a, __m256 out[4]) {  // an 8 x 4 transpose
    const __m256 r0 = _mm256_loadu_ps(a), r1 = _mm256_loadu_ps(a + 8), r2 = _mm256_loadu_ps(a + 16),
                 r3 = _mm256_loadu_ps(a + 24);  // rows (0 1), (2 3), (4 5), (6 7)
    const __m256 t0 = _mm256_unpacklo_ps(r0, r1), t1 = _mm256_unpackhi_ps(r0, r1);
    const __m256 t2 = _mm256_unpacklo_ps(r2, r3), t3 = _mm256_unpackhi_ps(r2, r3);
    // column k in the row order (0 2 4 6 | 1 3 5 7), then put in order
    const __m256i order = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
    out[0] = _mm256_permutevar8x32_ps(_mm256_shuffle_ps(t0, t2, _MM_SHUFFLE(1, 0, 1, 0)), order);
    out[1] = _mm256_permutevar8x32_ps(_mm256_shuffle_ps(t0, t2, _MM_SHUFFLE(3, 2, 3, 2)), order);
    out[2] = _mm256_permutevar8x32_ps(_mm256_shuffle_ps(t1, t3, _MM_SHUFFLE(1, 0, 1, 0)), order);
    out[3] = _mm256_permutevar8x32_ps(_mm256_shuffle_ps(t1, t3, _MM_SHUFFLE(3, 2, 3, 2)), order);
  }
};
#endif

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

  static Lanes gather(const T* base, LaneIndex<T> i) {
    return i.first_row >= 0 ? Lanes(R::load(base + i.first_row)) : Lanes(R::gather(base, i.i));
  }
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
  friend LaneMask<T> operator>=(Lanes a, Lanes b) { return {a.v >= b.v}; }
};

// V consecutive values per lane, each lane from its own address, transposed: out[k] lane l = rows[l][k]. The
// passes' grid reads (a stencil row's W nodes of C values are W * C consecutive values) and their reads of particle
// rows in the strip schedule's order (x, v, C, F: D or D * D consecutive values) take them instead of V gathers. On
// the Zen 4 this was measured on, a gather cost several times the loads and shuffles that replace it: a standalone
// loop over the peer 128² disk's stencil rows (18 float64 values a particle) took 10.0-10.7 ns a particle with
// gathers, 3.0-3.1 with these loads; the peer step's A/B is in the README (Speed). Chunks of 4, then 2, then 1
// value; every load stays inside the lane's V values. AVX2 registers only: where kLaneRows is false the callers
// gather (the AVX-512 levels, whose gathers were not measured against loads).
//
// MPMTORCH_LANE_GATHERS=1 (read once per process) sends those reads back to the gathers, for the test that both give
// the same bits (tests/test_cpu_lanes.py) and for timing the two.
inline bool lane_gathers_forced() {
  static const bool forced = [] {
    const char* value = std::getenv("MPMTORCH_LANE_GATHERS");
    return value != nullptr && value[0] != '\0' && value[0] != '0';
  }();
  return forced;
}

#if !(defined(__AVX512F__) && defined(__AVX512DQ__))
template <typename T>
constexpr bool kLaneRows = true;

template <int V>
inline void load_lane_rows(const double* const (&rows)[4], __m256d (&out)[V]) {
  int k = 0;
  for (; k + 4 <= V; k += 4) {  // a 4 x 4 transpose
    const __m256d r0 = _mm256_loadu_pd(rows[0] + k), r1 = _mm256_loadu_pd(rows[1] + k),
                  r2 = _mm256_loadu_pd(rows[2] + k), r3 = _mm256_loadu_pd(rows[3] + k);
    const __m256d t0 = _mm256_unpacklo_pd(r0, r1), t1 = _mm256_unpackhi_pd(r0, r1);
    const __m256d t2 = _mm256_unpacklo_pd(r2, r3), t3 = _mm256_unpackhi_pd(r2, r3);
    out[k] = _mm256_permute2f128_pd(t0, t2, 0x20);
    out[k + 1] = _mm256_permute2f128_pd(t1, t3, 0x20);
    out[k + 2] = _mm256_permute2f128_pd(t0, t2, 0x31);
    out[k + 3] = _mm256_permute2f128_pd(t1, t3, 0x31);
  }
  if (V - k >= 2) {  // (a0 a1 | c0 c1), (b0 b1 | d0 d1) -> (a0 b0 c0 d0), (a1 b1 c1 d1)
    const __m256d u0 =
        _mm256_insertf128_pd(_mm256_castpd128_pd256(_mm_loadu_pd(rows[0] + k)), _mm_loadu_pd(rows[2] + k), 1);
    const __m256d u1 =
        _mm256_insertf128_pd(_mm256_castpd128_pd256(_mm_loadu_pd(rows[1] + k)), _mm_loadu_pd(rows[3] + k), 1);
    out[k] = _mm256_unpacklo_pd(u0, u1);
    out[k + 1] = _mm256_unpackhi_pd(u0, u1);
    k += 2;
  }
  if (V - k == 1) out[k] = _mm256_set_pd(rows[3][k], rows[2][k], rows[1][k], rows[0][k]);
}

template <int V>
inline void load_lane_rows(const float* const (&rows)[8], __m256 (&out)[V]) {
  int k = 0;
  for (; k + 4 <= V; k += 4) {  // lanes l and l + 4 share a register, then a 4 x 4 transpose within each half
    __m256 q[4];
    for (int l = 0; l < 4; ++l)
      q[l] = _mm256_insertf128_ps(_mm256_castps128_ps256(_mm_loadu_ps(rows[l] + k)), _mm_loadu_ps(rows[l + 4] + k),
                                  1);
    const __m256 t0 = _mm256_unpacklo_ps(q[0], q[1]), t1 = _mm256_unpackhi_ps(q[0], q[1]);
    const __m256 t2 = _mm256_unpacklo_ps(q[2], q[3]), t3 = _mm256_unpackhi_ps(q[2], q[3]);
    out[k] = _mm256_shuffle_ps(t0, t2, _MM_SHUFFLE(1, 0, 1, 0));
    out[k + 1] = _mm256_shuffle_ps(t0, t2, _MM_SHUFFLE(3, 2, 3, 2));
    out[k + 2] = _mm256_shuffle_ps(t1, t3, _MM_SHUFFLE(1, 0, 1, 0));
    out[k + 3] = _mm256_shuffle_ps(t1, t3, _MM_SHUFFLE(3, 2, 3, 2));
  }
  if (V - k >= 2) {  // 64-bit pairs: (0 1 | 4 5) and (2 3 | 6 7) lanes, then the even / odd values
    __m128 x[4];
    for (int h = 0; h < 4; ++h) {  // lanes (0 1), (2 3), (4 5), (6 7)
      // __m64 may alias the floats
      const __m128 lo = _mm_loadl_pi(_mm_setzero_ps(), reinterpret_cast<const __m64*>(rows[2 * h] + k));
      x[h] = _mm_loadh_pi(lo, reinterpret_cast<const __m64*>(rows[2 * h + 1] + k));
    }
    const __m256 y0 = _mm256_insertf128_ps(_mm256_castps128_ps256(x[0]), x[2], 1);
    const __m256 y1 = _mm256_insertf128_ps(_mm256_castps128_ps256(x[1]), x[3], 1);
    out[k] = _mm256_shuffle_ps(y0, y1, _MM_SHUFFLE(2, 0, 2, 0));
    out[k + 1] = _mm256_shuffle_ps(y0, y1, _MM_SHUFFLE(3, 1, 3, 1));
    k += 2;
  }
  if (V - k == 1)
    out[k] = _mm256_set_ps(rows[7][k], rows[6][k], rows[5][k], rows[4][k], rows[3][k], rows[2][k], rows[1][k],
                           rows[0][k]);
}
#else
template <typename T>
constexpr bool kLaneRows = false;
template <int V, typename Rows, typename Out>
void load_lane_rows(const Rows& rows, Out& out);  // not defined: the callers' `if constexpr (kLaneRows<T>)` drops it
#endif

// Where each lane's row of K values starts in an [n, K] array (lane l: row particle.i[l]).
template <typename T>
struct LaneRowStarts {
  const T* at[LaneRegs<T>::kWidth];
};
template <int K, typename T>
LaneRowStarts<T> particle_rows(const T* a, LaneIndex<T> particle) {
  constexpr int N = LaneRegs<T>::kWidth;
  alignas(64) int32_t row[N];
  for (int l = 0; l < N; ++l) row[l] = particle.i[l];
  LaneRowStarts<T> r;
  for (int l = 0; l < N; ++l) r.at[l] = a + int64_t(row[l]) * K;
  return r;
}

// Row `particle` of an [n, D] / [n, D, D] array, per lane: loaded whole and transposed, in one piece where the lanes
// are consecutive rows and RowShuffle has the row length, else row by row (load_lane_rows); gathered at the AVX-512
// levels.
template <int D, typename T>
MPM_HOST_DEVICE Vec<Lanes<T>, D> gather_vec(const T* a, LaneIndex<T> particle) {
  Vec<Lanes<T>, D> r;
  if constexpr (RowShuffle<T, D>::kHas) {
    if (particle.first_row >= 0) {
      typename LaneRegs<T>::Value v[D];
      RowShuffle<T, D>::load(a + particle.first_row * D, v);
      for (int c = 0; c < D; ++c) r[c] = Lanes<T>(v[c]);
      return r;
    }
  }
  if constexpr (kLaneRows<T>) {
    if (!lane_gathers_forced()) {
      typename LaneRegs<T>::Value v[D];
      load_lane_rows<D>(particle_rows<D>(a, particle).at, v);
      for (int c = 0; c < D; ++c) r[c] = Lanes<T>(v[c]);
      return r;
    }
  }
  for (int c = 0; c < D; ++c) r[c] = Lanes<T>::gather(a, particle * D + c);
  return r;
}
template <int D, typename T>
MPM_HOST_DEVICE Mat<Lanes<T>, D> gather_mat(const T* a, LaneIndex<T> particle) {
  Mat<Lanes<T>, D> r;
  if constexpr (RowShuffle<T, D * D>::kHas) {
    if (particle.first_row >= 0) {
      typename LaneRegs<T>::Value v[D * D];
      RowShuffle<T, D * D>::load(a + particle.first_row * (D * D), v);
      for (int e = 0; e < D * D; ++e) r.m[e / D][e % D] = Lanes<T>(v[e]);
      return r;
    }
  }
  if constexpr (kLaneRows<T>) {
    if (!lane_gathers_forced()) {
      typename LaneRegs<T>::Value v[D * D];
      load_lane_rows<D * D>(particle_rows<D * D>(a, particle).at, v);
      for (int e = 0; e < D * D; ++e) r.m[e / D][e % D] = Lanes<T>(v[e]);
      return r;
    }
  }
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
