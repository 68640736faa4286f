// CPU kernels of the transfer ops: p2g, g2p, p2g_mass and their backward ops.
// Scatters use the strip schedule (deterministic); gathers run in parallel over particles.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <torch/library.h>

#include "../glue/transfer_ops.h"
#include "../kernel_args.h"
#include "mpmtorch/transfer.h"
#include "strip_schedule.h"
#include "stencils_cpu.h"

namespace mpmtorch {
namespace {

constexpr int64_t kParticleGrain = 256;

// The CPU kernels of the transfer ops, as the backend policy of TransferOps (csrc/glue/transfer_ops.h).
struct CpuTransfer : CpuBackend {
  template <typename T, int D, int Order>
static Status p2g(const at::Tensor&, const ParticleInputs<T, D>& in, const GridSpec<T, D>& g, T dt, T* grid_mass,
                  T* grid_momentum) {
  const T *x = in.x, *v = in.v, *C = in.C, *tau = in.tau, *m = in.m, *vol = in.vol;
  const int64_t n = in.n;
  Status st;
  const auto bins = stencil_bins<T, D, Order>(x, n, g, st);
  if (!st.ok()) return st;
  const StripSchedule schedule(bins.data(), n, grid_strips<T, D, Order>(g));
  const T dinv = inertia_inv<T, D, Order>(g);
  schedule.for_each([&](int64_t p) {
    Stencil<T, D, Order> s;
    s.build(Vec<T, D>::load(x + p * D), g);
    const Mat<T, D> A =
        affine_momentum(m[p], vol[p], Mat<T, D>::load(C + p * D * D), Mat<T, D>::load(tau + p * D * D), dt, dinv);
    p2g_particle(s, g, m[p], Vec<T, D>::load(v + p * D), A, grid_mass, grid_momentum, PlainAdd{});
  });
  return st;
}

  template <typename T, int D, int Order>
static Status p2g_backward(const at::Tensor&, const ParticleInputs<T, D>& in, const GridSpec<T, D>& g, T dt,
                           const T* ggm, const T* ggp, const P2GGrads<T, D>& out) {
  const T *x = in.x, *v = in.v, *C = in.C, *tau = in.tau, *m = in.m, *vol = in.vol;
  T *gx = out.x, *gv = out.v, *gC = out.C, *gtau = out.tau, *gm = out.m, *gvol = out.vol;
  const int64_t n = in.n;
  Status st;
  stencil_bins<T, D, Order>(x, n, g, st);
  if (!st.ok()) return st;
  const T dinv = inertia_inv<T, D, Order>(g);
  cpu_parallel_for(0, n, kParticleGrain, [&](int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p) {
      Stencil<T, D, Order> s;
      s.build(Vec<T, D>::load(x + p * D), g);
      const Mat<T, D> Cp = Mat<T, D>::load(C + p * D * D);
      const Mat<T, D> taup = Mat<T, D>::load(tau + p * D * D);
      const Mat<T, D> A = affine_momentum(m[p], vol[p], Cp, taup, dt, dinv);
      Vec<T, D> grad_x, grad_v;
      Mat<T, D> grad_A;
      T grad_m;
      p2g_particle_vjp(s, g, m[p], Vec<T, D>::load(v + p * D), A, ggm, ggp, grad_x, grad_v, grad_A, grad_m);
      const T s_tau = -dt * vol[p] * dinv;
      Mat<T, D> grad_C, grad_tau;
      for (int a = 0; a < D; ++a)
        for (int b = 0; b < D; ++b) {
          grad_C.m[a][b] = m[p] * grad_A.m[a][b];
          grad_tau.m[a][b] = s_tau * grad_A.m[a][b];
        }
      grad_x.store(gx + p * D);
      grad_v.store(gv + p * D);
      grad_C.store(gC + p * D * D);
      grad_tau.store(gtau + p * D * D);
      gm[p] = grad_m + frobenius_dot(grad_A, Cp);
      gvol[p] = -dt * dinv * frobenius_dot(grad_A, taup);
    }
  });
  return st;
}

  template <typename T, int D, int Order>
static Status g2p(const at::Tensor& xt, const T* grid_v, const GridSpec<T, D>& g, T* v, T* C) {
  const T* x = xt.data_ptr<T>();
  const int64_t n = xt.size(0);
  Status st;
  stencil_bins<T, D, Order>(x, n, g, st);
  if (!st.ok()) return st;
  const T dinv = inertia_inv<T, D, Order>(g);
  cpu_parallel_for(0, n, kParticleGrain, [&](int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p) {
      Stencil<T, D, Order> s;
      s.build(Vec<T, D>::load(x + p * D), g);
      Vec<T, D> vp;
      Mat<T, D> Cp;
      g2p_particle(s, g, dinv, grid_v, vp, Cp);
      vp.store(v + p * D);
      Cp.store(C + p * D * D);
    }
  });
  return st;
}

  template <typename T, int D, int Order>
static Status g2p_backward(const at::Tensor& xt, const T* gv, const T* gC, const T* grid_v, const GridSpec<T, D>& g,
                           T* grad_grid_v, T* grad_x) {
  const T* x = xt.data_ptr<T>();
  const int64_t n = xt.size(0);
  Status st;
  const auto bins = stencil_bins<T, D, Order>(x, n, g, st);
  if (!st.ok()) return st;
  const T dinv = inertia_inv<T, D, Order>(g);
  // dL/dv_i is a scatter, so the pass runs in strip order (race-free, deterministic); dL/dx is gathered in the same
  // stencil loop.
  const StripSchedule schedule(bins.data(), n, grid_strips<T, D, Order>(g));
  schedule.for_each([&](int64_t p) {
    Stencil<T, D, Order> s;
    s.build(Vec<T, D>::load(x + p * D), g);
    Vec<T, D> grad_xp;
    g2p_particle_vjp(s, g, dinv, grid_v, Vec<T, D>::load(gv + p * D), Mat<T, D>::load(gC + p * D * D), grad_grid_v,
                     grad_xp, true, true, PlainAdd{});
    grad_xp.store(grad_x + p * D);
  });
  return st;
}

  template <typename T, int D, int Order>
static Status p2g_mass(const at::Tensor& xt, const T* m, const GridSpec<T, D>& g, T* grid_mass) {
  const T* x = xt.data_ptr<T>();
  const int64_t n = xt.size(0);
  Status st;
  const auto bins = stencil_bins<T, D, Order>(x, n, g, st);
  if (!st.ok()) return st;
  const StripSchedule schedule(bins.data(), n, grid_strips<T, D, Order>(g));
  schedule.for_each([&](int64_t p) {
    Stencil<T, D, Order> s;
    s.build(Vec<T, D>::load(x + p * D), g);
    p2g_mass_particle(s, g, m[p], grid_mass, PlainAdd{});
  });
  return st;
}

  template <typename T, int D, int Order>
static Status p2g_mass_backward(const at::Tensor& xt, const T* ggm, const T* m, const GridSpec<T, D>& g, T* gx,
                                T* gm) {
  const T* x = xt.data_ptr<T>();
  const int64_t n = xt.size(0);
  Status st;
  stencil_bins<T, D, Order>(x, n, g, st);
  if (!st.ok()) return st;
  cpu_parallel_for(0, n, kParticleGrain, [&](int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p) {
      Stencil<T, D, Order> s;
      s.build(Vec<T, D>::load(x + p * D), g);
      Vec<T, D> grad_x;
      p2g_mass_particle_vjp(s, g, m[p], ggm, grad_x, gm[p]);
      grad_x.store(gx + p * D);
    }
  });
  return st;
}

};

}  // namespace

TORCH_LIBRARY_IMPL(mpmtorch, CPU, m) { TransferOps<CpuTransfer>::register_impls(m); }

}  // namespace mpmtorch
