// The built-in material stress op and its backward op, written once for every backend, for D = 2 and 3 (the
// dimension is F.size(1): F [N, D, D]).
//
// Backend policy B provides:
//   B::guard(F)
//   B::stress<T, D>(F, mu, lam, material, n, tau) -> Status      (kUndefinedStress / kInvalidMaterial with the particle)
//   B::stress_backward<T, D>(grad_tau, F, mu, lam, material, n, gF, gmu, glam) -> Status
#pragma once

#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <torch/library.h>

#include <tuple>

#include "../kernel_args.h"

namespace mpmtorch {

template <typename B>
struct MaterialOps {
  static at::Tensor kirchhoff_stress(const at::Tensor& F, const at::Tensor& mu, const at::Tensor& lam,
                                     const at::Tensor& material) {
    const char* op = "mpmtorch.kirchhoff_stress";
    thread_status() = Status{};
    check_material_inputs(op, F, mu, lam, material);
    const auto guard = B::guard(F);
    at::Tensor tau = output_like<B>(F);
    const int64_t n = F.size(0);
    if (n == 0) return tau;
    AT_DISPATCH_FLOATING_TYPES(F.scalar_type(), "kirchhoff_stress", [&] {
      const auto fn = F.size(1) == 3 ? &B::template stress<scalar_t, 3> : &B::template stress<scalar_t, 2>;
      const Status st = fn(F.data_ptr<scalar_t>(), mu.data_ptr<scalar_t>(), lam.data_ptr<scalar_t>(),
                           material.data_ptr<int32_t>(), n, tau.data_ptr<scalar_t>());
      raise_if_failed(op, st, st.argument == StatusArg::kMaterial ? material : F);
    });
    return tau;
  }

  static std::tuple<at::Tensor, at::Tensor, at::Tensor> kirchhoff_stress_backward(const at::Tensor& grad_tau,
                                                                                  const at::Tensor& F,
                                                                                  const at::Tensor& mu,
                                                                                  const at::Tensor& lam,
                                                                                  const at::Tensor& material) {
    const char* op = "mpmtorch.kirchhoff_stress_backward";
    thread_status() = Status{};
    check_material_inputs(op, F, mu, lam, material);
    const auto G = grad_tau.contiguous();
    check_particles(op, "grad_tau", G, F.size(0), {F.size(1), F.size(1)}, F);
    const auto guard = B::guard(F);
    at::Tensor gF = output_like<B>(F), gmu = output_like<B>(mu), glam = output_like<B>(lam);
    const int64_t n = F.size(0);
    if (n == 0) return {gF, gmu, glam};
    AT_DISPATCH_FLOATING_TYPES(F.scalar_type(), "kirchhoff_stress_backward", [&] {
      const auto fn =
          F.size(1) == 3 ? &B::template stress_backward<scalar_t, 3> : &B::template stress_backward<scalar_t, 2>;
      const Status st = fn(
          G.data_ptr<scalar_t>(), F.data_ptr<scalar_t>(), mu.data_ptr<scalar_t>(), lam.data_ptr<scalar_t>(),
          material.data_ptr<int32_t>(), n, gF.data_ptr<scalar_t>(), gmu.data_ptr<scalar_t>(),
          glam.data_ptr<scalar_t>());
      raise_if_failed(op, st, F);
    });
    return {gF, gmu, glam};
  }

  static void register_impls(torch::Library& m) {
    m.impl("kirchhoff_stress", &kirchhoff_stress);
    m.impl("kirchhoff_stress_backward", &kirchhoff_stress_backward);
  }
};

}  // namespace mpmtorch
