// The substep ops' 12 non-tensor arguments as one value, and calls of ops through the dispatcher with them. Shared by
// the autograd registration (csrc/autograd.cpp) and the multi-step rollout op (csrc/rollout.cpp); both live in _C.
#pragma once

#include <ATen/ATen.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/csrc/autograd/custom_function.h>

#include <tuple>
#include <vector>

// The dispatcher handle of op `name` with C++ signature Sig, looked up once per call site (the lambda gives each
// site its own static; handles stay valid for the life of the library).
#define MPMTORCH_OP(Sig, name)                                                                      \
  ([]() -> const c10::TypedOperatorHandle<Sig>& {                                                   \
    static const auto handle = c10::Dispatcher::singleton().findSchemaOrThrow(name, "").typed<Sig>(); \
    return handle;                                                                                  \
  }())

namespace mpmtorch {

// The schema's grid, grid-update and clamp groups, in schema order: every substep op's schema ends with them. An
// owning copy, for what outlives the op call (an autograd node's saved data); the kernels' glue reads the same 12
// arguments as views and checks them (SubstepArgs, csrc/glue/substep_ops.h), which stays free of autograd headers.
struct SubstepScalars {
  std::vector<double> origin;
  double dx;
  std::vector<int64_t> res;
  int64_t order;
  double dt;
  std::vector<double> gravity;
  double drag;
  double mass_threshold;
  std::vector<int64_t> wall_kind;
  std::vector<int64_t> wall_band;
  bool clamp;
  int64_t tiles;

  static SubstepScalars of(c10::ArrayRef<double> origin, double dx, c10::ArrayRef<int64_t> res, int64_t order,
                           double dt, c10::ArrayRef<double> gravity, double drag, double mass_threshold,
                           c10::ArrayRef<int64_t> wall_kind, c10::ArrayRef<int64_t> wall_band, bool clamp,
                           int64_t tiles) {
    return {origin.vec(), dx,        res.vec(),      order, dt, gravity.vec(), drag, mass_threshold,
            wall_kind.vec(), wall_band.vec(), clamp, tiles};
  }

  // Kept by an autograd forward for its backward.
  void save(torch::autograd::AutogradContext* ctx) const {
    auto& d = ctx->saved_data;
    d["origin"] = origin;
    d["dx"] = dx;
    d["res"] = res;
    d["order"] = order;
    d["dt"] = dt;
    d["gravity"] = gravity;
    d["drag"] = drag;
    d["mass_threshold"] = mass_threshold;
    d["wall_kind"] = wall_kind;
    d["wall_band"] = wall_band;
    d["clamp"] = clamp;
    d["tiles"] = tiles;
  }
  static SubstepScalars load(torch::autograd::AutogradContext* ctx) {
    auto& d = ctx->saved_data;
    return {d["origin"].toDoubleVector(), d["dx"].toDouble(),          d["res"].toIntVector(),
            d["order"].toInt(),           d["dt"].toDouble(),          d["gravity"].toDoubleVector(),
            d["drag"].toDouble(),         d["mass_threshold"].toDouble(), d["wall_kind"].toIntVector(),
            d["wall_band"].toIntVector(), d["clamp"].toBool(),         d["tiles"].toInt()};
  }
};

// op(tensors..., the 12 scalars, extra...): the scalars follow the tensors in every substep op's schema.
template <typename Sig, typename... Tensors>
auto call_substep_op(const c10::TypedOperatorHandle<Sig>& op, const SubstepScalars& a, const Tensors&... tensors) {
  return op.call(tensors..., a.origin, a.dx, a.res, a.order, a.dt, a.gravity, a.drag, a.mass_threshold, a.wall_kind,
                 a.wall_band, a.clamp, a.tiles);
}

using Floats = c10::ArrayRef<double>;
using Ints = c10::ArrayRef<int64_t>;
using SubstepElasticSig = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor>(
    const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
    const at::Tensor&, const at::Tensor&, const at::Tensor&, Floats, double, Ints, int64_t, double, Floats, double,
    double, Ints, Ints, bool, int64_t);
using SubstepElasticBackwardSig =
    std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>(
        const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
        const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
        const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, Floats, double,
        Ints, int64_t, double, Floats, double, double, Ints, Ints, bool, int64_t);

// The states a multi-step rollout passes through, kept for its backward: x[k] and F[k] are step k's inputs
// (k < steps); v[k] and C[k] also hold the final state (k <= steps: step k's backward reads v[k + 1], C[k + 1]).
struct RolloutTrajectory {
  std::vector<at::Tensor> x, v, C, F;
};

// `steps` substep_elastic steps through the dispatcher (csrc/rollout.cpp); `keep`, where given, receives the
// trajectory.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> rollout_elastic_steps(
    const at::Tensor& x, const at::Tensor& v, const at::Tensor& C, const at::Tensor& F, const at::Tensor& mu,
    const at::Tensor& lam, const at::Tensor& material, const at::Tensor& mass, const at::Tensor& vol,
    const SubstepScalars& a, int64_t steps, RolloutTrajectory* keep);

}  // namespace mpmtorch
