// Small fixed-size vectors and matrices and the scalar functions the device math needs.
// Nothing here knows about torch: these headers are compiled verbatim by the CPU (g++) and CUDA (nvcc) kernels.
#pragma once

#include <cmath>
#include <cstdint>

#if defined(__CUDACC__)
#define MPM_HOST_DEVICE __host__ __device__ __forceinline__
#elif defined(__GNUC__)
// The per-node stencil helpers are small but called 9-16 times per particle; GCC otherwise keeps some out of line.
#define MPM_HOST_DEVICE inline __attribute__((always_inline))
#else
#define MPM_HOST_DEVICE inline
#endif

// Fully unroll a short loop of compile-time trip count (a stencil axis: 3 or 4 nodes).
#if defined(__CUDACC__)
#define MPM_UNROLL _Pragma("unroll")
#elif defined(__GNUC__)
#define MPM_UNROLL _Pragma("GCC unroll 4")
#else
#define MPM_UNROLL
#endif

namespace mpmtorch {

// Overloads instead of std:: so the same call compiles in device code for float and double.
MPM_HOST_DEVICE float mpm_floor(float a) { return floorf(a); }
MPM_HOST_DEVICE double mpm_floor(double a) { return floor(a); }
MPM_HOST_DEVICE float mpm_sqrt(float a) { return sqrtf(a); }
MPM_HOST_DEVICE double mpm_sqrt(double a) { return sqrt(a); }
MPM_HOST_DEVICE float mpm_log(float a) { return logf(a); }
MPM_HOST_DEVICE double mpm_log(double a) { return log(a); }
MPM_HOST_DEVICE float mpm_abs(float a) { return fabsf(a); }
MPM_HOST_DEVICE double mpm_abs(double a) { return fabs(a); }
#if defined(__CUDA_ARCH__)
MPM_HOST_DEVICE bool mpm_isfinite(float a) { return isfinite(a); }
MPM_HOST_DEVICE bool mpm_isfinite(double a) { return isfinite(a); }
#else
inline bool mpm_isfinite(float a) { return std::isfinite(a); }
inline bool mpm_isfinite(double a) { return std::isfinite(a); }
#endif

// The scalar type of T: T itself here; a block of SIMD lanes (csrc/cpu/lanes.h) names its element type.
template <typename T>
struct ScalarOf {
  using type = T;
};

// a where c holds, else b: straight-line code that a block of SIMD lanes runs too (lanes.h overloads it for masks).
template <typename T>
MPM_HOST_DEVICE T mpm_select(bool c, T a, T b) {
  return c ? a : b;
}

// Whether the condition holds anywhere: here c itself; for a lane mask, in any lane (a loop runs while any lane
// still needs it).
MPM_HOST_DEVICE bool mpm_any(bool c) { return c; }

template <typename T, int D>
struct Vec {
  T a[D];
  MPM_HOST_DEVICE T& operator[](int i) { return a[i]; }
  MPM_HOST_DEVICE const T& operator[](int i) const { return a[i]; }
  MPM_HOST_DEVICE static Vec zero() {
    Vec r;
    for (int i = 0; i < D; ++i) r.a[i] = T(0);
    return r;
  }
  MPM_HOST_DEVICE static Vec load(const T* p) {
    Vec r;
    for (int i = 0; i < D; ++i) r.a[i] = p[i];
    return r;
  }
  MPM_HOST_DEVICE void store(T* p) const {
    for (int i = 0; i < D; ++i) p[i] = a[i];
  }
};

// Row-major D x D matrix: m[i][j] is row i, column j; load/store use the same layout as a torch [.., D, D] tensor.
template <typename T, int D>
struct Mat {
  T m[D][D];
  MPM_HOST_DEVICE static Mat zero() {
    Mat r;
    for (int i = 0; i < D; ++i)
      for (int j = 0; j < D; ++j) r.m[i][j] = T(0);
    return r;
  }
  MPM_HOST_DEVICE static Mat identity() {
    Mat r = zero();
    for (int i = 0; i < D; ++i) r.m[i][i] = T(1);
    return r;
  }
  MPM_HOST_DEVICE static Mat load(const T* p) {
    Mat r;
    for (int i = 0; i < D; ++i)
      for (int j = 0; j < D; ++j) r.m[i][j] = p[i * D + j];
    return r;
  }
  MPM_HOST_DEVICE void store(T* p) const {
    for (int i = 0; i < D; ++i)
      for (int j = 0; j < D; ++j) p[i * D + j] = m[i][j];
  }
};

template <typename T, int D>
MPM_HOST_DEVICE Mat<T, D> matmul(const Mat<T, D>& A, const Mat<T, D>& B) {
  Mat<T, D> r = Mat<T, D>::zero();
  for (int i = 0; i < D; ++i)
    for (int k = 0; k < D; ++k)
      for (int j = 0; j < D; ++j) r.m[i][j] += A.m[i][k] * B.m[k][j];
  return r;
}

// A B^T
template <typename T, int D>
MPM_HOST_DEVICE Mat<T, D> matmul_nt(const Mat<T, D>& A, const Mat<T, D>& B) {
  Mat<T, D> r = Mat<T, D>::zero();
  for (int i = 0; i < D; ++i)
    for (int j = 0; j < D; ++j)
      for (int k = 0; k < D; ++k) r.m[i][j] += A.m[i][k] * B.m[j][k];
  return r;
}

// A^T B
template <typename T, int D>
MPM_HOST_DEVICE Mat<T, D> matmul_tn(const Mat<T, D>& A, const Mat<T, D>& B) {
  Mat<T, D> r = Mat<T, D>::zero();
  for (int k = 0; k < D; ++k)
    for (int i = 0; i < D; ++i)
      for (int j = 0; j < D; ++j) r.m[i][j] += A.m[k][i] * B.m[k][j];
  return r;
}

template <typename T, int D>
MPM_HOST_DEVICE Vec<T, D> matvec(const Mat<T, D>& A, const Vec<T, D>& x) {
  Vec<T, D> r = Vec<T, D>::zero();
  for (int i = 0; i < D; ++i)
    for (int j = 0; j < D; ++j) r[i] += A.m[i][j] * x[j];
  return r;
}

// A^T x
template <typename T, int D>
MPM_HOST_DEVICE Vec<T, D> matvec_t(const Mat<T, D>& A, const Vec<T, D>& x) {
  Vec<T, D> r = Vec<T, D>::zero();
  for (int i = 0; i < D; ++i)
    for (int j = 0; j < D; ++j) r[j] += A.m[i][j] * x[i];
  return r;
}

template <typename T, int D>
MPM_HOST_DEVICE T frobenius_dot(const Mat<T, D>& A, const Mat<T, D>& B) {
  T s = T(0);
  for (int i = 0; i < D; ++i)
    for (int j = 0; j < D; ++j) s += A.m[i][j] * B.m[i][j];
  return s;
}

template <typename T, int D>
MPM_HOST_DEVICE bool all_finite(const Mat<T, D>& A) {
  bool ok = true;
  for (int i = 0; i < D; ++i)
    for (int j = 0; j < D; ++j) ok = ok && mpm_isfinite(A.m[i][j]);
  return ok;
}

template <typename T, int D>
MPM_HOST_DEVICE bool all_finite(const Vec<T, D>& a) {
  bool ok = true;
  for (int i = 0; i < D; ++i) ok = ok && mpm_isfinite(a[i]);
  return ok;
}

template <int B, int E>
struct IntPow {
  static constexpr int value = B * IntPow<B, E - 1>::value;
};
template <int B>
struct IntPow<B, 0> {
  static constexpr int value = 1;
};

}  // namespace mpmtorch
