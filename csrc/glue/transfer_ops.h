// The transfer ops (p2g, g2p, p2g_mass and their backward ops), written once for every backend: argument checks,
// output allocation, dispatch over dimension / spline order / dtype, and raising the kernels' status.
//
// Backend policy B (csrc/cpu/cpu_backend.h, csrc/cuda/cuda_backend.h) provides:
//   B::guard(x)                           device guard for the op's tensors (all on x's device, checked here first)
//   B::p2g<T, D, O>(x, in, g, dt, grid_mass, grid_momentum) -> Status          scatter into zeroed grids
//   B::p2g_backward<T, D, O>(x, in, g, dt, ggm, ggp, out) -> Status            gradients into zeroed `out`
//   B::g2p<T, D, O>(x, grid_v, g, v, C) -> Status
//   B::g2p_backward<T, D, O>(x, grad_v, grad_C, grid_v, g, grad_grid_v, grad_x) -> Status   grad_grid_v zeroed
//   B::p2g_mass<T, D, O>(x, mass, g, grid_mass) -> Status
//   B::p2g_mass_backward<T, D, O>(x, ggm, mass, g, gx, gm) -> Status
// Pointers are contiguous arrays on the backend's device; `x` is the position tensor (for scratch allocation).
// A kernel reports the first failing particle as a Status and never writes out of bounds for it.
#pragma once

#include <ATen/ATen.h>
#include <torch/library.h>

#include <tuple>

#include "../kernel_args.h"
#include "../kernel_io.h"

namespace mpmtorch {

template <typename T, int D>
ParticleInputs<T, D> particle_inputs(const at::Tensor& x, const at::Tensor& v, const at::Tensor& C,
                                     const at::Tensor& tau, const at::Tensor& m, const at::Tensor& vol) {
  return {x.data_ptr<T>(), v.data_ptr<T>(), C.data_ptr<T>(), tau.data_ptr<T>(), m.data_ptr<T>(), vol.data_ptr<T>(),
          x.size(0)};
}

// The resolution of a velocity grid grid_v [*res, D], checked like a res argument.
inline c10::IntArrayRef check_grid_v(const char* op, const at::Tensor& grid_v, const at::Tensor& x,
                                     c10::ArrayRef<double> origin, double dx, int64_t order, int64_t D) {
  TORCH_CHECK_VALUE(grid_v.dim() == D + 1 && grid_v.size(D) == D, op, ": grid_v must have shape [res..., ", D,
                    "], got ", grid_v.sizes());
  const auto res = grid_v.sizes().slice(0, D);
  check_grid_args(op, origin, dx, res, order, D);
  check_grid(op, "grid_v", grid_v, res, D, x);
  return res;
}

template <typename B>
struct TransferOps {
  static std::tuple<at::Tensor, at::Tensor> p2g(const at::Tensor& x, const at::Tensor& v, const at::Tensor& C,
                                                const at::Tensor& stress, const at::Tensor& mass,
                                                const at::Tensor& vol, c10::ArrayRef<double> origin, double dx,
                                                c10::ArrayRef<int64_t> res, int64_t order, double dt) {
    const char* op = "mpmtorch.p2g";
    thread_status() = Status{};
    const int64_t D = check_positions(op, x);
    check_transfer_inputs(op, x, v, C, stress, mass, vol, D);
    check_grid_args(op, origin, dx, res, order, D);
    check_dt(op, dt);
    const auto guard = B::guard(x);
    at::Tensor grid_mass = allocate(op, [&] { return at::zeros(grid_shape(res, 0), x.options()); });
    at::Tensor grid_momentum = allocate(op, [&] { return at::zeros(grid_shape(res, D), x.options()); });
    if (x.size(0) == 0) return {grid_mass, grid_momentum};
    dispatch_kernel(op, D, order, x.scalar_type(), [&](auto types) {
      using T = typename decltype(types)::scalar_t;
      constexpr int kD = decltype(types)::kD, kO = decltype(types)::kO;
      const auto g = make_grid_spec<T, kD>(op, origin, dx, res);
      const Status st = allocate(op, [&] {
        return B::template p2g<T, kD, kO>(x, particle_inputs<T, kD>(x, v, C, stress, mass, vol), g,
                                          static_cast<T>(dt), grid_mass.data_ptr<T>(), grid_momentum.data_ptr<T>());
      });
      raise_if_failed(op, st, x);
    });
    return {grid_mass, grid_momentum};
  }

  static std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> p2g_backward(
      const at::Tensor& grad_grid_mass, const at::Tensor& grad_grid_momentum, const at::Tensor& x,
      const at::Tensor& v, const at::Tensor& C, const at::Tensor& stress, const at::Tensor& mass,
      const at::Tensor& vol, c10::ArrayRef<double> origin, double dx, c10::ArrayRef<int64_t> res, int64_t order,
      double dt) {
    const char* op = "mpmtorch.p2g_backward";
    thread_status() = Status{};
    const int64_t D = check_positions(op, x);
    check_transfer_inputs(op, x, v, C, stress, mass, vol, D);
    check_grid_args(op, origin, dx, res, order, D);
    check_dt(op, dt);
    const auto ggm = grad_grid_mass.contiguous();
    const auto ggp = grad_grid_momentum.contiguous();
    check_grid(op, "grad_grid_mass", ggm, res, 0, x);
    check_grid(op, "grad_grid_momentum", ggp, res, D, x);
    const auto guard = B::guard(x);
    auto gx = at::zeros_like(x), gv = at::zeros_like(v), gC = at::zeros_like(C), gtau = at::zeros_like(stress);
    auto gm = at::zeros_like(mass), gvol = at::zeros_like(vol);
    if (x.size(0) == 0) return {gx, gv, gC, gtau, gm, gvol};
    dispatch_kernel(op, D, order, x.scalar_type(), [&](auto types) {
      using T = typename decltype(types)::scalar_t;
      constexpr int kD = decltype(types)::kD, kO = decltype(types)::kO;
      const auto g = make_grid_spec<T, kD>(op, origin, dx, res);
      const P2GGrads<T, kD> out{gx.data_ptr<T>(),   gv.data_ptr<T>(), gC.data_ptr<T>(),
                                gtau.data_ptr<T>(), gm.data_ptr<T>(), gvol.data_ptr<T>()};
      const Status st = allocate(op, [&] {
        return B::template p2g_backward<T, kD, kO>(x, particle_inputs<T, kD>(x, v, C, stress, mass, vol), g,
                                                   static_cast<T>(dt), ggm.data_ptr<T>(), ggp.data_ptr<T>(), out);
      });
      raise_if_failed(op, st, x);
    });
    return {gx, gv, gC, gtau, gm, gvol};
  }

  static std::tuple<at::Tensor, at::Tensor> g2p(const at::Tensor& grid_v, const at::Tensor& x,
                                                c10::ArrayRef<double> origin, double dx, int64_t order) {
    const char* op = "mpmtorch.g2p";
    thread_status() = Status{};
    const int64_t D = check_positions(op, x);
    const auto res = check_grid_v(op, grid_v, x, origin, dx, order, D);
    const int64_t n = x.size(0);
    const auto guard = B::guard(x);
    auto v = at::zeros({n, D}, x.options());
    auto C = at::zeros({n, D, D}, x.options());
    if (n == 0) return {v, C};
    dispatch_kernel(op, D, order, x.scalar_type(), [&](auto types) {
      using T = typename decltype(types)::scalar_t;
      constexpr int kD = decltype(types)::kD, kO = decltype(types)::kO;
      const auto g = make_grid_spec<T, kD>(op, origin, dx, res);
      const Status st = B::template g2p<T, kD, kO>(x, grid_v.data_ptr<T>(), g, v.data_ptr<T>(), C.data_ptr<T>());
      raise_if_failed(op, st, x);
    });
    return {v, C};
  }

  static std::tuple<at::Tensor, at::Tensor> g2p_backward(const at::Tensor& grad_v, const at::Tensor& grad_C,
                                                         const at::Tensor& grid_v, const at::Tensor& x,
                                                         c10::ArrayRef<double> origin, double dx, int64_t order) {
    const char* op = "mpmtorch.g2p_backward";
    thread_status() = Status{};
    const int64_t D = check_positions(op, x);
    const auto res = check_grid_v(op, grid_v, x, origin, dx, order, D);
    const int64_t n = x.size(0);
    const auto gv = grad_v.contiguous();
    const auto gC = grad_C.contiguous();
    check_particles(op, "grad_v", gv, n, {D}, x);
    check_particles(op, "grad_C", gC, n, {D, D}, x);
    const auto guard = B::guard(x);
    auto grad_grid_v = at::zeros_like(grid_v);
    auto grad_x = at::zeros_like(x);
    if (n == 0) return {grad_grid_v, grad_x};
    dispatch_kernel(op, D, order, x.scalar_type(), [&](auto types) {
      using T = typename decltype(types)::scalar_t;
      constexpr int kD = decltype(types)::kD, kO = decltype(types)::kO;
      const auto g = make_grid_spec<T, kD>(op, origin, dx, res);
      const Status st = B::template g2p_backward<T, kD, kO>(x, gv.data_ptr<T>(), gC.data_ptr<T>(),
                                                            grid_v.data_ptr<T>(), g, grad_grid_v.data_ptr<T>(),
                                                            grad_x.data_ptr<T>());
      raise_if_failed(op, st, x);
    });
    return {grad_grid_v, grad_x};
  }

  static at::Tensor p2g_mass(const at::Tensor& x, const at::Tensor& mass, c10::ArrayRef<double> origin, double dx,
                             c10::ArrayRef<int64_t> res, int64_t order) {
    const char* op = "mpmtorch.p2g_mass";
    thread_status() = Status{};
    const int64_t D = check_positions(op, x);
    check_grid_args(op, origin, dx, res, order, D);
    check_particles(op, "mass", mass, x.size(0), {}, x);
    const auto guard = B::guard(x);
    at::Tensor grid_mass = allocate(op, [&] { return at::zeros(grid_shape(res, 0), x.options()); });
    if (x.size(0) == 0) return grid_mass;
    dispatch_kernel(op, D, order, x.scalar_type(), [&](auto types) {
      using T = typename decltype(types)::scalar_t;
      constexpr int kD = decltype(types)::kD, kO = decltype(types)::kO;
      const auto g = make_grid_spec<T, kD>(op, origin, dx, res);
      const Status st = allocate(op, [&] {
        return B::template p2g_mass<T, kD, kO>(x, mass.data_ptr<T>(), g, grid_mass.data_ptr<T>());
      });
      raise_if_failed(op, st, x);
    });
    return grid_mass;
  }

  static std::tuple<at::Tensor, at::Tensor> p2g_mass_backward(const at::Tensor& grad_grid_mass, const at::Tensor& x,
                                                              const at::Tensor& mass, c10::ArrayRef<double> origin,
                                                              double dx, c10::ArrayRef<int64_t> res, int64_t order) {
    const char* op = "mpmtorch.p2g_mass_backward";
    thread_status() = Status{};
    const int64_t D = check_positions(op, x);
    check_grid_args(op, origin, dx, res, order, D);
    check_particles(op, "mass", mass, x.size(0), {}, x);
    const auto ggm = grad_grid_mass.contiguous();
    check_grid(op, "grad_grid_mass", ggm, res, 0, x);
    const auto guard = B::guard(x);
    auto gx = at::zeros_like(x), gm = at::zeros_like(mass);
    if (x.size(0) == 0) return {gx, gm};
    dispatch_kernel(op, D, order, x.scalar_type(), [&](auto types) {
      using T = typename decltype(types)::scalar_t;
      constexpr int kD = decltype(types)::kD, kO = decltype(types)::kO;
      const auto g = make_grid_spec<T, kD>(op, origin, dx, res);
      const Status st = B::template p2g_mass_backward<T, kD, kO>(x, ggm.data_ptr<T>(), mass.data_ptr<T>(), g,
                                                                 gx.data_ptr<T>(), gm.data_ptr<T>());
      raise_if_failed(op, st, x);
    });
    return {gx, gm};
  }

  // The one place each backend's table of transfer ops is written (called from its TORCH_LIBRARY_IMPL).
  static void register_impls(torch::Library& m) {
    m.impl("p2g", &p2g);
    m.impl("p2g_backward", &p2g_backward);
    m.impl("g2p", &g2p);
    m.impl("g2p_backward", &g2p_backward);
    m.impl("p2g_mass", &p2g_mass);
    m.impl("p2g_mass_backward", &p2g_mass_backward);
  }
};

}  // namespace mpmtorch
