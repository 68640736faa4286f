// 3D closest rotation (polar decomposition F = R S with det R = +1), its VJP, and the 3D Kirchhoff stress
// tau = P F^T of the built-in materials beside its VJP. Device math only: no torch headers.
//
// Two ways to R, taken per particle (lane):
//   - Newton's polar iteration X <- (X + X^-T) / 2 from X = F (closest_rotation_by_newton_3d), where det F > 0 and it
//     converges within kPolarNewtonMaxSteps (singular values within about 0.07..13): one division a step, no
//     square root; K^-1 (below) from K's cofactors. Every particle of the peer scenes (sigma 0.87-1.17) takes it.
//   - Otherwise a rotation-signed SVD F = U Sigma V^T (det U = det V = +1) (closest_rotation_by_svd_3d):
//     1. cyclic Jacobi on the symmetric F^T F gives V and sigma_i^2, sorted descending, det V forced to +1;
//     2. B = F V is orthogonalized by Gram-Schmidt, u3 = u1 x u2 (so det U = +1) and sigma_i = u_i . (F v_i);
//     R = U V^T is then refined by Newton steps on skew(R^T F) = 0.
// S = R^T F = V diag(sigma) V^T. sigma_1 >= sigma_2 >= |sigma_3| >= 0 except the sign of sigma_3,
// which is the sign of det F: an inverted F (det F < 0) gets its smallest singular value negated (Irving et al. 2004,
// Stomakhin et al. 2012), so R stays a rotation. For det F < 0, R is the rotation closest to F in the Frobenius norm
// and S is symmetric but indefinite (one negative eigenvalue); R is not the orthogonal polar factor of F (that one has
// det -1, and is what Newton's iteration would find, so those F take the SVD). Rank-deficient F: a missing u2 is any
// unit vector orthogonal to u1, F = 0 gives R = I.
// Accuracy: F^T F squares the condition number, so the SVD's R loses about kappa(F)^2 ulps in directions of tiny
// sigma before its refinement; Newton's R is within a few ulps of the SVD's (tests/test_rotation3_header.py).
//
// Derivative (Stomakhin et al. 2012 technical note; ChainQueen, Hu et al. 2018b): with Omega = R^T dR skew and
// S symmetric, the skew part of R^T dF = Omega S + dS is (Omega S + S Omega) / 2, and for Omega = [w]_x
//     Omega S + S Omega = [ (tr(S) I - S) w ]_x,
// so  K w = axial(R^T dF - dF^T R),  K = tr(S) I - S = V diag(s2 + s3, s1 + s3, s1 + s2) V^T,  dR = R [w]_x.
// Its denominators are sums sigma_j + sigma_k, not the differences sigma_i - sigma_j of a naive SVD backward, so the
// derivative is finite and exact where singular values repeat (F = I: K = 2 I). K is singular only where R itself
// is not differentiable: sigma_2 + sigma_3 = 0 (an inverted F with |sigma_3| = sigma_2, or rank(F) <= 1). There the
// eigen-directions of K with |sigma_j + sigma_k| <= rotation3_singular_eps are dropped (a pseudo-inverse): R is
// treated as locally constant along them, like the 2D closed form at its singular set.
// VJP: for G = dL/dR, let A = R^T G and g = (A21 - A12, A02 - A20, A10 - A01) (so <G, R [w]_x> = g . w);
// then y = K^+ g and dL/dF = R [y]_x. The forward returns K^+ beside R (a symmetric 3x3), so the VJP is a product.
//
// Materials (ids as material.h): 0 fixed-corotated P = 2 mu (F - R) + lam (J - 1) cof(F); 1 neo-Hookean
// tau = mu (F F^T - I) + lam log(J) I, undefined for J <= 0 (returns false, tau = 0); 2 fluid tau = k J (J - 1) I,
// k = lam + mu. cof(F) = J F^-T is written out, so J -> 0 stays finite.
//
// Straight-line code: every data-dependent choice (Newton's or the SVD's R, a Jacobi rotation's branch, the sort, the
// rank-deficient cases, the pseudo-inverse) is a select (mpm_select) on a condition that is a bool here and a lane
// mask for a block of particles in SIMD lanes (csrc/cpu/lanes.h), so the same source runs per particle (CPU, CUDA)
// and per block. The Newton and Jacobi loops stop when no lane has anything left to do; a lane that has converged is
// left as it is by the steps its neighbours still need, and the SVD runs only where some lane of the block needs it,
// so each particle gets the values it gets alone.
#pragma once

#include "mpmtorch/common.h"

namespace mpmtorch {

// Below this |sigma_j + sigma_k| the rotation's derivative along that axis is dropped (same values as the 2D
// rotation_singular_eps of material.h, where the 2D analogue of sigma_1 + sigma_2 is r = |(F00 + F11, F10 - F01)|).
template <typename T>
MPM_HOST_DEVICE typename ScalarOf<T>::type rotation3_singular_eps() {
  using S = typename ScalarOf<T>::type;
  return sizeof(S) == 4 ? S(1e-6) : S(1e-12);
}

// Cyclic Jacobi converges quadratically; 3x3 in double reaches round-off in about 5 sweeps.
constexpr int kJacobiMaxSweeps = 20;

template <typename T>
MPM_HOST_DEVICE typename ScalarOf<T>::type rot3_machine_eps() {
  using S = typename ScalarOf<T>::type;
  return sizeof(S) == 4 ? S(1.1920929e-7) : S(2.220446049250313e-16);
}

template <typename T>
MPM_HOST_DEVICE T det_3d(const Mat<T, 3>& F) {
  return F.m[0][0] * (F.m[1][1] * F.m[2][2] - F.m[1][2] * F.m[2][1]) -
         F.m[0][1] * (F.m[1][0] * F.m[2][2] - F.m[1][2] * F.m[2][0]) +
         F.m[0][2] * (F.m[1][0] * F.m[2][1] - F.m[1][1] * F.m[2][0]);
}

// Gamma(A, B)_ij = eps_imn eps_jpq A_mp B_nq: cof(F) = Gamma(F, F) / 2, d cof(F) = Gamma(F, dF), and, Gamma being
// symmetric in this sense, the adjoint of dF -> Gamma(F, dF) is H -> Gamma(H, F).
template <typename T>
MPM_HOST_DEVICE Mat<T, 3> cross_cofactor_3d(const Mat<T, 3>& A, const Mat<T, 3>& B) {
  Mat<T, 3> r;
  for (int i = 0; i < 3; ++i) {
    const int i1 = (i + 1) % 3, i2 = (i + 2) % 3;
    for (int j = 0; j < 3; ++j) {
      const int j1 = (j + 1) % 3, j2 = (j + 2) % 3;
      r.m[i][j] = A.m[i1][j1] * B.m[i2][j2] - A.m[i1][j2] * B.m[i2][j1] - A.m[i2][j1] * B.m[i1][j2] +
                  A.m[i2][j2] * B.m[i1][j1];
    }
  }
  return r;
}

template <typename T>
MPM_HOST_DEVICE Mat<T, 3> cofactor_3d(const Mat<T, 3>& F) {
  Mat<T, 3> r;
  for (int i = 0; i < 3; ++i) {
    const int i1 = (i + 1) % 3, i2 = (i + 2) % 3;
    for (int j = 0; j < 3; ++j) {
      const int j1 = (j + 1) % 3, j2 = (j + 2) % 3;
      r.m[i][j] = F.m[i1][j1] * F.m[i2][j2] - F.m[i1][j2] * F.m[i2][j1];
    }
  }
  return r;
}

// [w]_x, the skew matrix with [w]_x v = w x v.
template <typename T>
MPM_HOST_DEVICE Mat<T, 3> skew_3d(const Vec<T, 3>& w) {
  Mat<T, 3> r = Mat<T, 3>::zero();
  r.m[0][1] = -w[2];
  r.m[0][2] = w[1];
  r.m[1][0] = w[2];
  r.m[1][2] = -w[0];
  r.m[2][0] = -w[1];
  r.m[2][1] = w[0];
  return r;
}

// Eigen-decomposition of a symmetric A = V diag(lambda) V^T by cyclic Jacobi rotations; lambda unsorted.
template <typename T>
MPM_HOST_DEVICE void symmetric_eigen_3d(const Mat<T, 3>& A_in, T lambda[3], Mat<T, 3>& V) {
  using S = typename ScalarOf<T>::type;
  // A scaled by its largest diagonal entry (of a positive semi-definite A, its largest entry): the eigenvectors
  // are those of A_in, the eigenvalues scaled back at the end. Where that entry is 0, subnormal, inf or NaN, A_in
  // is taken as it is (the sweeps then find it converged or leave it, as before).
  const T amax = mpm_select(A_in.m[0][0] < A_in.m[1][1], A_in.m[1][1], A_in.m[0][0]);
  const T top = mpm_select(amax < A_in.m[2][2], A_in.m[2][2], amax);
  const auto scalable = (top >= S(sizeof(S) == 4 ? 1.1754944e-38 : 2.2250738585072014e-308)) &
                        (top <= S(sizeof(S) == 4 ? 3.4028235e38 : 1.7976931348623157e308));
  const T scale = mpm_select(scalable, top, T(1));
  const T inv_scale = T(1) / scale;
  Mat<T, 3> A;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) A.m[i][j] = A_in.m[i][j] * inv_scale;
  V = Mat<T, 3>::identity();
  const S eps = rot3_machine_eps<T>();
  for (int sweep = 0; sweep < kJacobiMaxSweeps; ++sweep) {
    const T off = A.m[0][1] * A.m[0][1] + A.m[0][2] * A.m[0][2] + A.m[1][2] * A.m[1][2];
    const T diag = A.m[0][0] * A.m[0][0] + A.m[1][1] * A.m[1][1] + A.m[2][2] * A.m[2][2];
    // False on off == 0 and on NaN. A converged matrix is not rotated again, so its test stays false: the sweeps
    // end for it exactly where the loop would have stopped for it alone.
    const auto unconverged = off > eps * eps * diag;
    if (!mpm_any(unconverged)) break;
    MPM_UNROLL  // p and q compile-time constants, so A and V can live in registers
    for (int k = 0; k < 3; ++k) {
      const int p = k == 2 ? 1 : 0;
      const int q = k == 0 ? 1 : 2;
      const T apq = A.m[p][q];
      // The rotation that zeroes apq: t = tan(phi) is the smaller root of t^2 + 2 theta t - 1 = 0, theta =
      // d / (2 apq), d = aqq - app (Numerical Recipes). Written without theta: with h = sqrt(d^2 + 4 apq^2) and
      // u = |d| + h, t = sgn(d) 2 apq / u (sgn(0) = 1), and 1 + t^2 = 2 h / u, so with w = 1 / sqrt(2 h u),
      // c = u w and s = sgn(d) 2 apq w: one division and two square roots where theta, t and c took three and
      // two, and none of the selects for huge theta (the float32 / float64 stress op 0.81x / 0.78x the time, README
      // Speed). A was scaled to entries of at most 1, so d^2 + 4 apq^2 <= 5 does not overflow; where it underflows
      // to 0 (apq and d below about 1e-19 of the largest entry in float32) the pair is left as it is, as negligible.
      const T d = A.m[q][q] - A.m[p][p];
      const T two_apq = T(2) * apq;
      const T h = mpm_sqrt(d * d + two_apq * two_apq);
      const auto rotate = unconverged & (apq != T(0)) & (h > T(0));
      const T u = mpm_abs(d) + h;
      const T w = T(1) / mpm_sqrt(T(2) * h * u);
      const T c = u * w;
      const T s = mpm_select(d < T(0), -two_apq, two_apq) * w;
      // A <- J^T A J and V <- V J for the plane rotation J (identity but J_pp = J_qq = c, J_pq = s, J_qp = -s),
      // written out: only rows and columns p and q change. Each entry is the sum the full 3x3 products formed, in
      // the same order (p < q), without their terms times 0 and 1, which added nothing: the same values for a
      // fraction of the work (the full products were most of a 3D step's stress). Where `rotate` is false (a
      // converged matrix, apq = 0) every entry keeps its value.
      for (int i = 0; i < 3; ++i) {  // columns p, q of A J
        const T aip = A.m[i][p], aiq = A.m[i][q];
        A.m[i][p] = mpm_select(rotate, aip * c + aiq * (-s), aip);
        A.m[i][q] = mpm_select(rotate, aip * s + aiq * c, aiq);
      }
      for (int j = 0; j < 3; ++j) {  // rows p, q of J^T (A J)
        const T apj = A.m[p][j], aqj = A.m[q][j];
        A.m[p][j] = mpm_select(rotate, c * apj + (-s) * aqj, apj);
        A.m[q][j] = mpm_select(rotate, s * apj + c * aqj, aqj);
      }
      A.m[p][q] = mpm_select(rotate, T(0), A.m[p][q]);
      A.m[q][p] = mpm_select(rotate, T(0), A.m[q][p]);
      for (int i = 0; i < 3; ++i) {  // columns p, q of V J
        const T vip = V.m[i][p], viq = V.m[i][q];
        V.m[i][p] = mpm_select(rotate, vip * c + viq * (-s), vip);
        V.m[i][q] = mpm_select(rotate, vip * s + viq * c, viq);
      }
    }
  }
  for (int i = 0; i < 3; ++i) lambda[i] = A.m[i][i] * scale;
}

// Rotation-signed SVD F = U diag(sigma) V^T with det U = det V = +1, sigma_1 >= sigma_2 >= |sigma_3|,
// sign(sigma_3) = sign(det F). See the file comment.
template <typename T>
MPM_HOST_DEVICE void signed_svd_3d(const Mat<T, 3>& F, Mat<T, 3>& U, T sigma[3], Mat<T, 3>& V) {
  using S = typename ScalarOf<T>::type;
  T lambda[3];
  symmetric_eigen_3d(matmul_tn(F, F), lambda, V);
  // Sort descending: a bubble sort of (lambda_j, column j of V), swapping on a strict <.
  for (int a = 0; a < 2; ++a)
    for (int b = 0; b < 2 - a; ++b) {
      const auto swap = lambda[b] < lambda[b + 1];
      const T lb = lambda[b];
      lambda[b] = mpm_select(swap, lambda[b + 1], lb);
      lambda[b + 1] = mpm_select(swap, lb, lambda[b + 1]);
      for (int i = 0; i < 3; ++i) {
        const T vb = V.m[i][b];
        V.m[i][b] = mpm_select(swap, V.m[i][b + 1], vb);
        V.m[i][b + 1] = mpm_select(swap, vb, V.m[i][b + 1]);
      }
    }
  const auto reflected = det_3d(V) < T(0);
  for (int i = 0; i < 3; ++i) V.m[i][2] = mpm_select(reflected, -V.m[i][2], V.m[i][2]);
  const Mat<T, 3> B = matmul(F, V);
  // Columns of B, orthonormalized. A tiny column is replaced so that U stays a rotation (rank-deficient F).
  T scale = T(0);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) scale = mpm_select(mpm_abs(B.m[i][j]) > scale, mpm_abs(B.m[i][j]), scale);
  const T tiny = scale * S(64) * rot3_machine_eps<T>();
  Vec<T, 3> u1, u2, u3;
  const T n1 = mpm_sqrt(B.m[0][0] * B.m[0][0] + B.m[1][0] * B.m[1][0] + B.m[2][0] * B.m[2][0]);
  // F = 0 (to round-off) where this is false: then R = V V^T = I (selected at the end).
  const auto nonzero = (n1 > tiny) & (n1 > T(0));
  for (int i = 0; i < 3; ++i) u1[i] = B.m[i][0] / n1;
  const T d = u1[0] * B.m[0][1] + u1[1] * B.m[1][1] + u1[2] * B.m[2][1];
  for (int i = 0; i < 3; ++i) u2[i] = B.m[i][1] - d * u1[i];
  T n2 = mpm_sqrt(u2[0] * u2[0] + u2[1] * u2[1] + u2[2] * u2[2]);
  // Where u2 vanishes: any unit vector orthogonal to u1, u1 x e for the axis e it is least aligned with.
  const auto rank_one = !(n2 > tiny);
  const auto axis1 = mpm_abs(u1[1]) < mpm_abs(u1[0]);
  const auto axis2 = mpm_abs(u1[2]) < mpm_select(axis1, mpm_abs(u1[1]), mpm_abs(u1[0]));
  Vec<T, 3> e;
  e[0] = mpm_select(axis1 | axis2, T(0), T(1));
  e[1] = mpm_select(axis1 & !axis2, T(1), T(0));
  e[2] = mpm_select(axis2, T(1), T(0));
  Vec<T, 3> w;
  w[0] = u1[1] * e[2] - u1[2] * e[1];
  w[1] = u1[2] * e[0] - u1[0] * e[2];
  w[2] = u1[0] * e[1] - u1[1] * e[0];
  const T nw = mpm_sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
  for (int i = 0; i < 3; ++i) u2[i] = mpm_select(rank_one, w[i], u2[i]);
  n2 = mpm_select(rank_one, nw, n2);
  for (int i = 0; i < 3; ++i) u2[i] = u2[i] / n2;
  u3[0] = u1[1] * u2[2] - u1[2] * u2[1];
  u3[1] = u1[2] * u2[0] - u1[0] * u2[2];
  u3[2] = u1[0] * u2[1] - u1[1] * u2[0];
  for (int i = 0; i < 3; ++i) {
    U.m[i][0] = u1[i];
    U.m[i][1] = u2[i];
    U.m[i][2] = u3[i];
  }
  for (int j = 0; j < 3; ++j) {
    T sj = T(0);
    for (int i = 0; i < 3; ++i) sj += U.m[i][j] * B.m[i][j];
    sigma[j] = sj;
  }
  for (int i = 0; i < 3; ++i) {
    sigma[i] = mpm_select(nonzero, sigma[i], T(0));
    for (int j = 0; j < 3; ++j) {
      const T delta = i == j ? T(1) : T(0);
      U.m[i][j] = mpm_select(nonzero, U.m[i][j], delta);
      V.m[i][j] = mpm_select(nonzero, V.m[i][j], delta);
    }
  }
}

// K^+ = V diag(1 / (sigma_j + sigma_k)) V^T for K = tr(S) I - S, S = V diag(sigma) V^T, its singular directions
// (|sigma_j + sigma_k| <= rotation3_singular_eps) dropped.
template <typename T>
MPM_HOST_DEVICE Mat<T, 3> rotation_system_inverse_3d(const Mat<T, 3>& V, const T sigma[3]) {
  const auto eps = rotation3_singular_eps<T>();
  T k_inv[3];
  for (int i = 0; i < 3; ++i) {
    const T k = sigma[(i + 1) % 3] + sigma[(i + 2) % 3];
    k_inv[i] = mpm_select(k > eps, T(1) / k, T(0));
  }
  Mat<T, 3> K_inv;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      K_inv.m[i][j] = V.m[i][0] * k_inv[0] * V.m[j][0] + V.m[i][1] * k_inv[1] * V.m[j][1] +
                      V.m[i][2] * k_inv[2] * V.m[j][2];
  return K_inv;
}

// Closest rotation R = U V^T of F through the signed SVD; also returns K^+ (K = tr(S) I - S, S = R^T F; the
// matrix the VJP solves with), its singular directions dropped.
// The SVD's R is refined by kPolarRefineSteps Newton steps on skew(R^T F) = 0 (R <- R cay(K^+ axial)),
// which recovers the accuracy F^T F loses for ill-conditioned F (float32 with sigma ratios of 1e5 and more).
constexpr int kPolarRefineSteps = 2;

template <typename T>
MPM_HOST_DEVICE Mat<T, 3> closest_rotation_by_svd_3d(const Mat<T, 3>& F, Mat<T, 3>& K_inv) {
  Mat<T, 3> U, V;
  T sigma[3];
  signed_svd_3d(F, U, sigma, V);
  Mat<T, 3> R = matmul_nt(U, V);
  const Mat<T, 3> K_inv_svd = rotation_system_inverse_3d(V, sigma);  // the refinement's, from the SVD's sigma
  for (int it = 0; it < kPolarRefineSteps; ++it) {
    const Mat<T, 3> Sp = matmul_tn(R, F);
    Vec<T, 3> h;
    h[0] = Sp.m[2][1] - Sp.m[1][2];
    h[1] = Sp.m[0][2] - Sp.m[2][0];
    h[2] = Sp.m[1][0] - Sp.m[0][1];
    Vec<T, 3> w = matvec(K_inv_svd, h);
    for (int i = 0; i < 3; ++i) w[i] *= T(0.5);
    // Cayley map of [w]_x: an exact rotation of angle 2 atan|w|, no trigonometry.
    const Mat<T, 3> W = skew_3d(w);
    const Mat<T, 3> W2 = matmul(W, W);
    const T c = T(2) / (T(1) + w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
    Mat<T, 3> Q = Mat<T, 3>::identity();
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) Q.m[i][j] += c * (W.m[i][j] + W2.m[i][j]);
    R = matmul(R, Q);
  }
  // Rayleigh quotients of the refined S = R^T F on V: the sigma whose sums are K's eigenvalues for the VJP.
  const Mat<T, 3> S = matmul_tn(R, F);
  for (int i = 0; i < 3; ++i) {
    const Vec<T, 3> v = {{V.m[0][i], V.m[1][i], V.m[2][i]}};
    const Vec<T, 3> Sv = matvec(S, v);
    sigma[i] = v[0] * Sv[0] + v[1] * Sv[1] + v[2] * Sv[2];
  }
  K_inv = rotation_system_inverse_3d(V, sigma);
  return R;
}

// Newton's iteration for the polar factor, X <- (X + X^-T) / 2 from X = F (Higham 1986), takes each singular value
// sigma to (sigma + 1 / sigma) / 2 and keeps the singular vectors: for det F > 0 it converges quadratically to
// R = U V^T, the rotation of the polar decomposition, with one division a step (X^-T = cof(X) / det X) and no
// square root, where the SVD above takes a few Jacobi sweeps of three rotations each (two square roots and a division
// a rotation), a sort, a Gram-Schmidt and two refinement steps (the stress op on F = I + 0.1 N: 0.42x the time in
// float32, 0.33x in float64; README Speed, "Newton's polar iteration").
// The error e of a singular value goes to e^2 / (2 (1 + e)), so a step that moved X by delta leaves an error of
// about delta^2 / 2: a lane stops once |delta|_F^2 <= eps (machine epsilon), its next step below rounding. On the
// peer scenes' deformation gradients (sigma within 0.87..1.17) float32 takes 3 steps, float64 4.
// Unscaled, the iteration halves a sigma far from 1 each step before it converges quadratically, so 8 steps reach
// rounding for sigma within about 0.07..13 in float64 (0.04..25 in float32). A lane not converged by then, and a lane
// with det F <= 0 (an inverted F, whose R is not the polar factor; F = 0; NaN), takes the SVD instead.
constexpr int kPolarNewtonMaxSteps = 8;

// X = R(F) and K_inv = K^-1 by Newton's iteration; returns where it converged (a bool, or a lane mask). Elsewhere
// X and K_inv are meaningless. A converged lane is not stepped again, so its values are those it gets alone.
template <typename T>
MPM_HOST_DEVICE auto closest_rotation_by_newton_3d(const Mat<T, 3>& F, Mat<T, 3>& X, Mat<T, 3>& K_inv)
    -> decltype(T(0) > T(0)) {
  const T eps = T(rot3_machine_eps<T>());
  const auto positive = det_3d(F) > T(0);  // false on NaN
  auto pending = positive;
  X = F;
  for (int step = 0; step < kPolarNewtonMaxSteps && mpm_any(pending); ++step) {
    const Mat<T, 3> cof = cofactor_3d(X);
    const T inv_det = T(1) / (X.m[0][0] * cof.m[0][0] + X.m[0][1] * cof.m[0][1] + X.m[0][2] * cof.m[0][2]);
    T moved = T(0);
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) {
        const T x = T(0.5) * (X.m[i][j] + cof.m[i][j] * inv_det);
        const T delta = x - X.m[i][j];
        moved = moved + delta * delta;
        X.m[i][j] = mpm_select(pending, x, X.m[i][j]);
      }
    pending = pending & !(moved <= eps);  // a NaN step stays pending, so it ends in the SVD
  }
  // K = tr(S) I - S for S = R^T F (symmetric at convergence; symmetrized), inverted by its cofactors: positive
  // definite, its eigenvalues sigma_j + sigma_k at least twice the smallest singular value, which is above about 0.07
  // wherever the iteration converged (K is singular only on the SVD's lanes).
  const Mat<T, 3> S = matmul_tn(X, F);
  const T trS = S.m[0][0] + S.m[1][1] + S.m[2][2];
  Mat<T, 3> K;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) K.m[i][j] = (i == j ? trS : T(0)) - T(0.5) * (S.m[i][j] + S.m[j][i]);
  const Mat<T, 3> cofK = cofactor_3d(K);
  const T inv_detK = T(1) / (K.m[0][0] * cofK.m[0][0] + K.m[0][1] * cofK.m[0][1] + K.m[0][2] * cofK.m[0][2]);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) K_inv.m[i][j] = cofK.m[i][j] * inv_detK;
  return positive & !pending;
}

// R(F) and K^+ for the VJP: Newton's iteration where it converges, the SVD in the other lanes (evaluated only where
// a lane needs it), so each particle gets the values it gets alone.
template <typename T>
MPM_HOST_DEVICE Mat<T, 3> closest_rotation_3d(const Mat<T, 3>& F, Mat<T, 3>& K_inv) {
  Mat<T, 3> R;
  const auto newton = closest_rotation_by_newton_3d(F, R, K_inv);
  if (mpm_any(!newton)) {
    Mat<T, 3> K_svd;
    const Mat<T, 3> R_svd = closest_rotation_by_svd_3d(F, K_svd);
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) {
        R.m[i][j] = mpm_select(newton, R.m[i][j], R_svd.m[i][j]);
        K_inv.m[i][j] = mpm_select(newton, K_inv.m[i][j], K_svd.m[i][j]);
      }
  }
  return R;
}

template <typename T>
MPM_HOST_DEVICE Mat<T, 3> closest_rotation_3d(const Mat<T, 3>& F) {
  Mat<T, 3> K_inv;
  return closest_rotation_3d(F, K_inv);
}

// VJP of R(F): G = dL/dR -> dL/dF = R [K^+ g]_x (file comment). R and K^+ from closest_rotation_3d.
template <typename T>
MPM_HOST_DEVICE Mat<T, 3> closest_rotation_3d_vjp(const Mat<T, 3>& R, const Mat<T, 3>& K_inv, const Mat<T, 3>& G) {
  const Mat<T, 3> A = matmul_tn(R, G);
  Vec<T, 3> g;
  g[0] = A.m[2][1] - A.m[1][2];
  g[1] = A.m[0][2] - A.m[2][0];
  g[2] = A.m[1][0] - A.m[0][1];
  return matmul(R, skew_3d(matvec(K_inv, g)));
}

// Fixed-corotated (material 0) in 3D, tau = P F^T, and its VJP: straight-line code, so the same source runs per
// particle and on a block of particles in SIMD lanes (csrc/cpu/lanes.h), as the 2D one in material.h.
// Also returns the rotation's R and K^+ (closest_rotation_3d), which the VJP below can take instead of decomposing F
// again: the same values, so the same bits.
template <typename T>
MPM_HOST_DEVICE Mat<T, 3> fixed_corotated_stress_3d(const Mat<T, 3>& F, T mu, T lam, Mat<T, 3>& R, Mat<T, 3>& K_inv) {
  const T J = det_3d(F);
  R = closest_rotation_3d(F, K_inv);
  const Mat<T, 3> cof = cofactor_3d(F);
  Mat<T, 3> P;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) P.m[i][j] = T(2) * mu * (F.m[i][j] - R.m[i][j]) + lam * (J - T(1)) * cof.m[i][j];
  return matmul_nt(P, F);
}

template <typename T>
MPM_HOST_DEVICE Mat<T, 3> fixed_corotated_stress_3d(const Mat<T, 3>& F, T mu, T lam) {
  Mat<T, 3> R, K_inv;
  return fixed_corotated_stress_3d(F, mu, lam, R, K_inv);
}

// The VJP given F's R and K^+ from closest_rotation_3d (or the stress above).
template <typename T>
MPM_HOST_DEVICE void fixed_corotated_stress_3d_vjp(const Mat<T, 3>& F, T mu, T lam, const Mat<T, 3>& G,
                                                   const Mat<T, 3>& R, const Mat<T, 3>& K_inv, Mat<T, 3>& grad_F,
                                                   T& grad_mu, T& grad_lam) {
  const T J = det_3d(F);
  const Mat<T, 3> cof = cofactor_3d(F);
  Mat<T, 3> P, FmR;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      FmR.m[i][j] = T(2) * (F.m[i][j] - R.m[i][j]);
      P.m[i][j] = mu * FmR.m[i][j] + lam * (J - T(1)) * cof.m[i][j];
    }
  // tau = P F^T:  dL/dP = G F,  dL/dF (from F^T) = G^T P.
  const Mat<T, 3> GP = matmul(G, F);
  grad_F = matmul_tn(G, P);
  const T gP_cof = frobenius_dot(GP, cof);
  const Mat<T, 3> dcof = cross_cofactor_3d(GP, F);
  const Mat<T, 3> dR = closest_rotation_3d_vjp(R, K_inv, GP);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      grad_F.m[i][j] += T(2) * mu * (GP.m[i][j] - dR.m[i][j]) +
                        lam * (gP_cof * cof.m[i][j] + (J - T(1)) * dcof.m[i][j]);
  grad_mu = frobenius_dot(GP, FmR);
  grad_lam = (J - T(1)) * gP_cof;
}

template <typename T>
MPM_HOST_DEVICE void fixed_corotated_stress_3d_vjp(const Mat<T, 3>& F, T mu, T lam, const Mat<T, 3>& G,
                                                   Mat<T, 3>& grad_F, T& grad_mu, T& grad_lam) {
  Mat<T, 3> K_inv;
  const Mat<T, 3> R = closest_rotation_3d(F, K_inv);
  fixed_corotated_stress_3d_vjp(F, mu, lam, G, R, K_inv, grad_F, grad_mu, grad_lam);
}

// Returns false where the material is undefined (neo-Hookean with J <= 0); tau is then left as zero.
template <typename T>
MPM_HOST_DEVICE bool kirchhoff_stress_3d(int32_t material, const Mat<T, 3>& F, T mu, T lam, Mat<T, 3>& tau) {
  const T J = det_3d(F);
  tau = Mat<T, 3>::zero();
  if (material == 0) {  // fixed-corotated
    tau = fixed_corotated_stress_3d(F, mu, lam);
    return true;
  }
  if (material == 1) {  // neo-Hookean
    if (!(J > T(0))) return false;
    const Mat<T, 3> FFt = matmul_nt(F, F);
    const T logJ = mpm_log(J);
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j)
        tau.m[i][j] = mu * (FFt.m[i][j] - (i == j ? T(1) : T(0))) + (i == j ? lam * logJ : T(0));
    return true;
  }
  if (material == 2) {  // weakly compressible fluid
    const T p = (lam + mu) * J * (J - T(1));
    for (int i = 0; i < 3; ++i) tau.m[i][i] = p;
    return true;
  }
  return false;
}

// VJP: given G = dL/dtau, dL/dF, dL/dmu, dL/dlam (zero where the material is undefined).
template <typename T>
MPM_HOST_DEVICE void kirchhoff_stress_3d_vjp(int32_t material, const Mat<T, 3>& F, T mu, T lam,
                                             const Mat<T, 3>& G, Mat<T, 3>& grad_F, T& grad_mu, T& grad_lam) {
  grad_F = Mat<T, 3>::zero();
  grad_mu = T(0);
  grad_lam = T(0);
  if (material == 0) {
    fixed_corotated_stress_3d_vjp(F, mu, lam, G, grad_F, grad_mu, grad_lam);
    return;
  }
  const T J = det_3d(F);
  const Mat<T, 3> cof = cofactor_3d(F);
  const T trG = G.m[0][0] + G.m[1][1] + G.m[2][2];
  if (material == 1) {
    if (!(J > T(0))) return;
    // dL/dF = mu (G + G^T) F + lam tr(G) F^-T, F^-T = cof / J.
    Mat<T, 3> Gs;
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) Gs.m[i][j] = G.m[i][j] + G.m[j][i];
    const Mat<T, 3> GsF = matmul(Gs, F);
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) grad_F.m[i][j] = mu * GsF.m[i][j] + lam * trG * cof.m[i][j] / J;
    grad_mu = frobenius_dot(G, matmul_nt(F, F)) - trG;
    grad_lam = trG * mpm_log(J);
    return;
  }
  if (material == 2) {
    const T k = lam + mu;
    const T gJ = trG * k * (T(2) * J - T(1));
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) grad_F.m[i][j] = gJ * cof.m[i][j];
    grad_mu = trG * J * (J - T(1));
    grad_lam = grad_mu;
    return;
  }
}

}  // namespace mpmtorch
