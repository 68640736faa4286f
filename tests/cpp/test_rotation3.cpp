// Test driver for csrc/include/mpmtorch/rotation3.h, built and run by tests/test_rotation3_header.py.
// stdin: one case per line, "dtype material mu lam F(9, row-major) G(9)", dtype 32 or 64.
// stdout: one line per case, "R(9) grad_F_rotation(9) tau(9) grad_F(9) grad_mu grad_lam ok newton R_newton(9)
// K_inv_newton(9) R_svd(9) K_inv_svd(9)", where grad_F_rotation is the VJP of R with cotangent G, grad_F, grad_mu,
// grad_lam the stress VJP with cotangent G, newton whether Newton's iteration converged (closest_rotation_3d then
// took its R), and the last four each path's R and K^+ on its own.
#include <cstdio>

#include "mpmtorch/rotation3.h"

using namespace mpmtorch;

template <typename T>
static void run_case(int material, double mu_in, double lam_in, const double* Fin, const double* Gin) {
  T f[9], g[9];
  for (int i = 0; i < 9; ++i) {
    f[i] = T(Fin[i]);
    g[i] = T(Gin[i]);
  }
  const Mat<T, 3> F = Mat<T, 3>::load(f), G = Mat<T, 3>::load(g);
  const T mu = T(mu_in), lam = T(lam_in);
  Mat<T, 3> K_inv;
  const Mat<T, 3> R = closest_rotation_3d(F, K_inv);
  const Mat<T, 3> gR = closest_rotation_3d_vjp(R, K_inv, G);
  Mat<T, 3> tau, gF;
  const bool ok = kirchhoff_stress_3d(material, F, mu, lam, tau);
  T gmu, glam;
  kirchhoff_stress_3d_vjp(material, F, mu, lam, G, gF, gmu, glam);
  Mat<T, 3> R_newton, K_newton, K_svd;
  const bool newton = closest_rotation_by_newton_3d(F, R_newton, K_newton);
  const Mat<T, 3> R_svd = closest_rotation_by_svd_3d(F, K_svd);
  const Mat<T, 3>* out[4] = {&R, &gR, &tau, &gF};
  for (int k = 0; k < 4; ++k)
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) std::printf("%.17g ", double(out[k]->m[i][j]));
  std::printf("%.17g %.17g %d %d", double(gmu), double(glam), ok ? 1 : 0, newton ? 1 : 0);
  const Mat<T, 3>* paths[4] = {&R_newton, &K_newton, &R_svd, &K_svd};
  for (int k = 0; k < 4; ++k)
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) std::printf(" %.17g", double(paths[k]->m[i][j]));
  std::printf("\n");
}

int main() {
  int dtype, material;
  double mu, lam, F[9], G[9];
  while (std::scanf("%d %d %lf %lf", &dtype, &material, &mu, &lam) == 4) {
    for (double& v : F)
      if (std::scanf("%lf", &v) != 1) return 2;
    for (double& v : G)
      if (std::scanf("%lf", &v) != 1) return 2;
    if (dtype == 32)
      run_case<float>(material, mu, lam, F, G);
    else
      run_case<double>(material, mu, lam, F, G);
  }
  return 0;
}
