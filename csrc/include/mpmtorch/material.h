// Kirchhoff stress tau = P F^T of the built-in materials, each beside its VJP. 2D closed forms here; the 3D stresses
// (polar decomposition with a safe derivative) are in mpmtorch/rotation3.h. kirchhoff_stress / kirchhoff_stress_vjp
// at the end pick the dimension from the matrix type, for kernels templated on D.
//
// Material ids (keep in sync with mpmtorch/materials.py):
//   0 fixed-corotated (Stomakhin et al. 2012): P = 2 mu (F - R) + lam (J - 1) cof(F), R the closest rotation
//     (det R = +1). cof(F) = J F^-T is written out, so J -> 0 stays finite and inverted F (J < 0) is handled.
//   1 neo-Hookean: tau = mu (F F^T - I) + lam log(J) I. Undefined for J <= 0: the kernel reports those particles.
//   2 weakly compressible fluid: tau = k J (J - 1) I with bulk modulus k = lam + mu; F's shape is irrelevant.
#pragma once

#include "mpmtorch/common.h"
#include "mpmtorch/rotation3.h"

namespace mpmtorch {

enum MaterialId : int32_t { kFixedCorotated = 0, kNeoHookean = 1, kFluid = 2, kNumMaterials = 3 };

// Below this |(F00 + F11, F10 - F01)| the closest rotation is undefined (F = [[a, b], [b, -a]], a reflection times
// a scale, det F <= 0). The closest rotation is discontinuous there, so the stress jumps across this set whatever R
// is chosen; R = I (treated as locally constant in the VJP) keeps the stress and its gradient finite.
template <typename T>
MPM_HOST_DEVICE typename ScalarOf<T>::type rotation_singular_eps() {
  using S = typename ScalarOf<T>::type;
  return sizeof(S) == 4 ? S(1e-6) : S(1e-12);
}

// 2D closest rotation of F: R = [[c, -s], [s, c]] with (c, s) = (a, b) / r, a = F00 + F11, b = F10 - F01; also
// 1 / r for the VJP. One division, not two: a / r and b / r were two divisions on the same r (the compiler may not
// turn them into one without fast-math), and in float64 lanes the divisions and the square root set the stress's
// pace (a double divide handles 4 lanes where a float one handles 8). a * (1 / r) is within one ulp of a / r.
template <typename T>
MPM_HOST_DEVICE void closest_rotation_2d(const Mat<T, 2>& F, T& c, T& s, T& r, T& inv_r) {
  const T a = F.m[0][0] + F.m[1][1];
  const T b = F.m[1][0] - F.m[0][1];
  r = mpm_sqrt(a * a + b * b);
  inv_r = T(1) / r;  // inf where r = 0: the selects below (and the VJP's) drop what it makes
  // A select, not a branch, so that a block of particles in SIMD lanes (csrc/cpu/lanes.h) runs it too.
  const auto regular = r > rotation_singular_eps<T>();
  c = mpm_select(regular, a * inv_r, T(1));
  s = mpm_select(regular, b * inv_r, T(0));
}

template <typename T>
MPM_HOST_DEVICE Mat<T, 2> cofactor_2d(const Mat<T, 2>& F) {
  Mat<T, 2> r;
  r.m[0][0] = F.m[1][1];
  r.m[0][1] = -F.m[1][0];
  r.m[1][0] = -F.m[0][1];
  r.m[1][1] = F.m[0][0];
  return r;
}

template <typename T>
MPM_HOST_DEVICE T det_2d(const Mat<T, 2>& F) {
  return F.m[0][0] * F.m[1][1] - F.m[0][1] * F.m[1][0];
}

// Returns false where the material is undefined (neo-Hookean with J <= 0); tau is then left as zero.
// Fixed-corotated (material 0) in 2D, tau = P F^T, and its VJP: straight-line code (the singular-R case is a select),
// so the same source runs per particle and on a block of particles in SIMD lanes (csrc/cpu/lanes.h).
template <typename T>
MPM_HOST_DEVICE Mat<T, 2> fixed_corotated_stress_2d(const Mat<T, 2>& F, T mu, T lam) {
  const T J = det_2d(F);
  T c, s, r, inv_r;
  closest_rotation_2d(F, c, s, r, inv_r);
  const Mat<T, 2> cof = cofactor_2d(F);
  Mat<T, 2> P;
  const T R[2][2] = {{c, -s}, {s, c}};
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 2; ++j) P.m[i][j] = T(2) * mu * (F.m[i][j] - R[i][j]) + lam * (J - T(1)) * cof.m[i][j];
  return matmul_nt(P, F);
}

template <typename T>
MPM_HOST_DEVICE void fixed_corotated_stress_2d_vjp(const Mat<T, 2>& F, T mu, T lam, const Mat<T, 2>& G,
                                                   Mat<T, 2>& grad_F, T& grad_mu, T& grad_lam) {
  const T J = det_2d(F);
  const Mat<T, 2> cof = cofactor_2d(F);
  T c, s, r, inv_r;
  closest_rotation_2d(F, c, s, r, inv_r);
  Mat<T, 2> P;
  const T R[2][2] = {{c, -s}, {s, c}};
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 2; ++j) P.m[i][j] = T(2) * mu * (F.m[i][j] - R[i][j]) + lam * (J - T(1)) * cof.m[i][j];
  // tau = P F^T:  dL/dP = G F,  dL/dF (from F^T) = G^T P.
  const Mat<T, 2> GP = matmul(G, F);
  grad_F = matmul_tn(G, P);
  // P = 2 mu (F - R) + lam (J - 1) cof(F)
  const T gP_cof = frobenius_dot(GP, cof);
  const Mat<T, 2> cof_GP = cofactor_2d(GP);  // adjoint of the linear map F -> cof(F) is itself
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 2; ++j)
      grad_F.m[i][j] += T(2) * mu * GP.m[i][j] + lam * (gP_cof * cof.m[i][j] + (J - T(1)) * cof_GP.m[i][j]);
  // Through R, where it is defined: R = R(theta), theta = atan2(b, a): dR/dtheta = [[-s, -c], [c, -s]],
  // dtheta = (a db - b da) / r^2 = (c db - s da) / r. (Where it is not, R = I is locally constant: the select keeps
  // grad_F as it is.)
  const auto regular = r > rotation_singular_eps<T>();
  const T g_theta = T(-2) * mu * (GP.m[0][0] * (-s) + GP.m[0][1] * (-c) + GP.m[1][0] * c + GP.m[1][1] * (-s));
  const T g_theta_r = g_theta * inv_r;
  const T ga = -g_theta_r * s;
  const T gb = g_theta_r * c;
  grad_F.m[0][0] = mpm_select(regular, grad_F.m[0][0] + ga, grad_F.m[0][0]);
  grad_F.m[1][1] = mpm_select(regular, grad_F.m[1][1] + ga, grad_F.m[1][1]);
  grad_F.m[1][0] = mpm_select(regular, grad_F.m[1][0] + gb, grad_F.m[1][0]);
  grad_F.m[0][1] = mpm_select(regular, grad_F.m[0][1] - gb, grad_F.m[0][1]);
  Mat<T, 2> FmR;
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 2; ++j) FmR.m[i][j] = T(2) * (F.m[i][j] - R[i][j]);
  grad_mu = frobenius_dot(GP, FmR);
  grad_lam = (J - T(1)) * gP_cof;
}

template <typename T>
MPM_HOST_DEVICE bool kirchhoff_stress_2d(int32_t material, const Mat<T, 2>& F, T mu, T lam, Mat<T, 2>& tau) {
  const T J = det_2d(F);
  tau = Mat<T, 2>::zero();
  if (material == kFixedCorotated) {
    tau = fixed_corotated_stress_2d(F, mu, lam);
    return true;
  }
  if (material == kNeoHookean) {
    if (!(J > T(0))) return false;
    const Mat<T, 2> FFt = matmul_nt(F, F);
    const T logJ = mpm_log(J);
    for (int i = 0; i < 2; ++i)
      for (int j = 0; j < 2; ++j) tau.m[i][j] = mu * (FFt.m[i][j] - (i == j ? T(1) : T(0))) + (i == j ? lam * logJ : T(0));
    return true;
  }
  if (material == kFluid) {
    const T p = (lam + mu) * J * (J - T(1));
    tau.m[0][0] = p;
    tau.m[1][1] = p;
    return true;
  }
  return false;
}

// VJP: given G = dL/dtau, accumulate dL/dF, dL/dmu, dL/dlam.
template <typename T>
MPM_HOST_DEVICE void kirchhoff_stress_2d_vjp(int32_t material, const Mat<T, 2>& F, T mu, T lam,
                                             const Mat<T, 2>& G, Mat<T, 2>& grad_F, T& grad_mu, T& grad_lam) {
  grad_F = Mat<T, 2>::zero();
  grad_mu = T(0);
  grad_lam = T(0);
  const T J = det_2d(F);
  const Mat<T, 2> cof = cofactor_2d(F);
  if (material == kFixedCorotated) {
    fixed_corotated_stress_2d_vjp(F, mu, lam, G, grad_F, grad_mu, grad_lam);
    return;
  }
  if (material == kNeoHookean) {
    if (!(J > T(0))) return;
    // tau = mu (F F^T - I) + lam log J I:  dL/dF = mu (G + G^T) F + lam tr(G) F^-T, F^-T = cof / J.
    const T trG = G.m[0][0] + G.m[1][1];
    Mat<T, 2> Gs;
    for (int i = 0; i < 2; ++i)
      for (int j = 0; j < 2; ++j) Gs.m[i][j] = G.m[i][j] + G.m[j][i];
    const Mat<T, 2> GsF = matmul(Gs, F);
    for (int i = 0; i < 2; ++i)
      for (int j = 0; j < 2; ++j) grad_F.m[i][j] = mu * GsF.m[i][j] + lam * trG * cof.m[i][j] / J;
    const Mat<T, 2> FFt = matmul_nt(F, F);
    grad_mu = frobenius_dot(G, FFt) - trG;
    grad_lam = trG * mpm_log(J);
    return;
  }
  if (material == kFluid) {
    // tau = k J (J - 1) I: dL/dJ = tr(G) k (2J - 1), dJ/dF = cof(F).
    const T trG = G.m[0][0] + G.m[1][1];
    const T k = lam + mu;
    const T gJ = trG * k * (T(2) * J - T(1));
    for (int i = 0; i < 2; ++i)
      for (int j = 0; j < 2; ++j) grad_F.m[i][j] = gJ * cof.m[i][j];
    grad_mu = trG * J * (J - T(1));
    grad_lam = grad_mu;
    return;
  }
}

// Dimension-generic entry points (overloads on Mat<T, 2> / Mat<T, 3>) for kernels templated on D.
template <typename T>
MPM_HOST_DEVICE bool kirchhoff_stress(int32_t material, const Mat<T, 2>& F, T mu, T lam, Mat<T, 2>& tau) {
  return kirchhoff_stress_2d<T>(material, F, mu, lam, tau);
}

template <typename T>
MPM_HOST_DEVICE bool kirchhoff_stress(int32_t material, const Mat<T, 3>& F, T mu, T lam, Mat<T, 3>& tau) {
  return kirchhoff_stress_3d<T>(material, F, mu, lam, tau);
}

// Fixed-corotated alone (straight-line code: also for a block of particles in SIMD lanes, csrc/cpu/lanes.h).
template <typename T>
MPM_HOST_DEVICE Mat<T, 2> fixed_corotated_stress(const Mat<T, 2>& F, T mu, T lam) {
  return fixed_corotated_stress_2d(F, mu, lam);
}

template <typename T>
MPM_HOST_DEVICE Mat<T, 3> fixed_corotated_stress(const Mat<T, 3>& F, T mu, T lam) {
  return fixed_corotated_stress_3d(F, mu, lam);
}

template <typename T>
MPM_HOST_DEVICE void fixed_corotated_stress_vjp(const Mat<T, 2>& F, T mu, T lam, const Mat<T, 2>& G,
                                                Mat<T, 2>& grad_F, T& grad_mu, T& grad_lam) {
  fixed_corotated_stress_2d_vjp(F, mu, lam, G, grad_F, grad_mu, grad_lam);
}

template <typename T>
MPM_HOST_DEVICE void fixed_corotated_stress_vjp(const Mat<T, 3>& F, T mu, T lam, const Mat<T, 3>& G,
                                                Mat<T, 3>& grad_F, T& grad_mu, T& grad_lam) {
  fixed_corotated_stress_3d_vjp(F, mu, lam, G, grad_F, grad_mu, grad_lam);
}

template <typename T>
MPM_HOST_DEVICE void kirchhoff_stress_vjp(int32_t material, const Mat<T, 2>& F, T mu, T lam, const Mat<T, 2>& G,
                                          Mat<T, 2>& grad_F, T& grad_mu, T& grad_lam) {
  kirchhoff_stress_2d_vjp<T>(material, F, mu, lam, G, grad_F, grad_mu, grad_lam);
}

template <typename T>
MPM_HOST_DEVICE void kirchhoff_stress_vjp(int32_t material, const Mat<T, 3>& F, T mu, T lam, const Mat<T, 3>& G,
                                          Mat<T, 3>& grad_F, T& grad_mu, T& grad_lam) {
  kirchhoff_stress_3d_vjp<T>(material, F, mu, lam, G, grad_F, grad_mu, grad_lam);
}

}  // namespace mpmtorch
