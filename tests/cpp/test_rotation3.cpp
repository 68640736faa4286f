// Test driver for csrc/include/mpmtorch/rotation3.h, built and run by tests/test_rotation3_header.py.
// stdin: one case per line, "dtype material mu lam F(9, row-major) G(9)", dtype 32 or 64.
// stdout: one line per case, "R(9) grad_F_rotation(9) tau(9) grad_F(9) grad_mu grad_lam ok", where
// grad_F_rotation is the VJP of R with cotangent G and grad_F, grad_mu, grad_lam the stress VJP with cotangent G.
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
  Mat<T, 3> V;
  T sigma[3];
  const Mat<T, 3> R = closest_rotation_3d(F, V, sigma);
  const Mat<T, 3> gR = closest_rotation_3d_vjp(R, V, sigma, G);
  Mat<T, 3> tau, gF;
  const bool ok = kirchhoff_stress_3d(material, F, mu, lam, tau);
  T gmu, glam;
  kirchhoff_stress_3d_vjp(material, F, mu, lam, G, gF, gmu, glam);
  const Mat<T, 3>* out[4] = {&R, &gR, &tau, &gF};
  for (int k = 0; k < 4; ++k)
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) std::printf("%.17g ", double(out[k]->m[i][j]));
  std::printf("%.17g %.17g %d\n", double(gmu), double(glam), ok ? 1 : 0);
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
