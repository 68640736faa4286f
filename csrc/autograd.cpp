// The one autograd registration of every op (dispatch key Autograd, for every backend): each forward op's
// derivative is its registered backward op, called through the dispatcher, so torch.library.opcheck and
// torch.compile see both. The public functions (mpmtorch/ops/functions.py) and direct torch.ops.mpmtorch.* calls
// go through the same registration.
//
// Why C++ and not torch.library.register_autograd: the Python registration costs ~100 us per call with gradients
// (torch.library fills the 18 schema defaults in Python on every call; measured on the substep), against a whole
// 64^2 step of ~150 us. Here the autograd layer adds a few microseconds.
#include <ATen/ATen.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/csrc/autograd/custom_function.h>
#include <torch/library.h>

#include <tuple>
#include <vector>

namespace mpmtorch {
namespace {

using at::Tensor;
using torch::autograd::AutogradContext;
using torch::autograd::variable_list;
using Floats = c10::ArrayRef<double>;
using Ints = c10::ArrayRef<int64_t>;

// The dispatcher handle of op `name` with C++ signature Sig, looked up once per call site (the lambda gives each
// site its own static; handles stay valid for the life of the library).
#define MPMTORCH_OP(Sig, name)                                                                      \
  ([]() -> const c10::TypedOperatorHandle<Sig>& {                                                   \
    static const auto handle = c10::Dispatcher::singleton().findSchemaOrThrow(name, "").typed<Sig>(); \
    return handle;                                                                                  \
  }())

// The cotangent of an output autograd did not reach (undefined), as the zeros the backward ops expect.
Tensor cotangent(const Tensor& g, const Tensor& like) { return g.defined() ? g.contiguous() : at::zeros_like(like); }

variable_list with_nones(variable_list grads, size_t n_none) {
  grads.resize(grads.size() + n_none);
  return grads;
}

// ------------------------------------------------------------------------------------------------ p2g

using P2GSig = std::tuple<Tensor, Tensor>(const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&,
                                          const Tensor&, Floats, double, Ints, int64_t, double);
using P2GBackwardSig = std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor>(
    const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&,
    const Tensor&, Floats, double, Ints, int64_t, double);

struct P2G : torch::autograd::Function<P2G> {
  static variable_list forward(AutogradContext* ctx, const Tensor& x, const Tensor& v, const Tensor& C,
                               const Tensor& stress, const Tensor& mass, const Tensor& vol,
                               std::vector<double> origin, double dx, std::vector<int64_t> res, int64_t order,
                               double dt) {
    at::AutoDispatchBelowADInplaceOrView below;
    auto out = MPMTORCH_OP(P2GSig, "mpmtorch::p2g").call(x, v, C, stress, mass, vol, origin, dx, res, order, dt);
    ctx->save_for_backward({x, v, C, stress, mass, vol});
    ctx->saved_data["origin"] = origin;
    ctx->saved_data["dx"] = dx;
    ctx->saved_data["res"] = res;
    ctx->saved_data["order"] = order;
    ctx->saved_data["dt"] = dt;
    return {std::get<0>(out), std::get<1>(out)};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto s = ctx->get_saved_variables();
    const auto res = ctx->saved_data["res"].toIntVector();
    const int64_t D = s[0].size(1);
    std::vector<int64_t> mom_shape(res);
    mom_shape.push_back(D);
    const Tensor ggm = grads[0].defined() ? grads[0].contiguous() : at::zeros(res, s[0].options());
    const Tensor ggp = grads[1].defined() ? grads[1].contiguous() : at::zeros(mom_shape, s[0].options());
    auto g = MPMTORCH_OP(P2GBackwardSig, "mpmtorch::p2g_backward")
                 .call(ggm, ggp, s[0], s[1], s[2], s[3], s[4], s[5], ctx->saved_data["origin"].toDoubleVector(),
                       ctx->saved_data["dx"].toDouble(), res, ctx->saved_data["order"].toInt(),
                       ctx->saved_data["dt"].toDouble());
    return with_nones({std::get<0>(g), std::get<1>(g), std::get<2>(g), std::get<3>(g), std::get<4>(g), std::get<5>(g)},
                      5);
  }
};

std::tuple<Tensor, Tensor> p2g_autograd(const Tensor& x, const Tensor& v, const Tensor& C, const Tensor& stress,
                                        const Tensor& mass, const Tensor& vol, Floats origin, double dx, Ints res,
                                        int64_t order, double dt) {
  auto out = P2G::apply(x, v, C, stress, mass, vol, origin.vec(), dx, res.vec(), order, dt);
  return {out[0], out[1]};
}

// ------------------------------------------------------------------------------------------------ g2p

using G2PSig = std::tuple<Tensor, Tensor>(const Tensor&, const Tensor&, Floats, double, int64_t);
using G2PBackwardSig = std::tuple<Tensor, Tensor>(const Tensor&, const Tensor&, const Tensor&, const Tensor&, Floats,
                                                  double, int64_t);

struct G2P : torch::autograd::Function<G2P> {
  static variable_list forward(AutogradContext* ctx, const Tensor& grid_v, const Tensor& x,
                               std::vector<double> origin, double dx, int64_t order) {
    at::AutoDispatchBelowADInplaceOrView below;
    auto out = MPMTORCH_OP(G2PSig, "mpmtorch::g2p").call(grid_v, x, origin, dx, order);
    ctx->save_for_backward({grid_v, x, std::get<1>(out)});
    ctx->saved_data["origin"] = origin;
    ctx->saved_data["dx"] = dx;
    ctx->saved_data["order"] = order;
    return {std::get<0>(out), std::get<1>(out)};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto s = ctx->get_saved_variables();  // grid_v, x, C (the shape of grad_C)
    auto g = MPMTORCH_OP(G2PBackwardSig, "mpmtorch::g2p_backward")
                 .call(cotangent(grads[0], s[1]), cotangent(grads[1], s[2]), s[0], s[1],
                       ctx->saved_data["origin"].toDoubleVector(), ctx->saved_data["dx"].toDouble(),
                       ctx->saved_data["order"].toInt());
    return with_nones({std::get<0>(g), std::get<1>(g)}, 3);
  }
};

std::tuple<Tensor, Tensor> g2p_autograd(const Tensor& grid_v, const Tensor& x, Floats origin, double dx,
                                        int64_t order) {
  auto out = G2P::apply(grid_v, x, origin.vec(), dx, order);
  return {out[0], out[1]};
}

// ------------------------------------------------------------------------------------------------ p2g_mass

using P2GMassSig = Tensor(const Tensor&, const Tensor&, Floats, double, Ints, int64_t);
using P2GMassBackwardSig = std::tuple<Tensor, Tensor>(const Tensor&, const Tensor&, const Tensor&, Floats, double,
                                                      Ints, int64_t);

struct P2GMass : torch::autograd::Function<P2GMass> {
  static Tensor forward(AutogradContext* ctx, const Tensor& x, const Tensor& mass, std::vector<double> origin,
                        double dx, std::vector<int64_t> res, int64_t order) {
    at::AutoDispatchBelowADInplaceOrView below;
    auto out = MPMTORCH_OP(P2GMassSig, "mpmtorch::p2g_mass").call(x, mass, origin, dx, res, order);
    ctx->save_for_backward({x, mass, out});
    ctx->saved_data["origin"] = origin;
    ctx->saved_data["dx"] = dx;
    ctx->saved_data["res"] = res;
    ctx->saved_data["order"] = order;
    return out;
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto s = ctx->get_saved_variables();  // x, mass, grid_mass (the shape of its cotangent)
    auto g = MPMTORCH_OP(P2GMassBackwardSig, "mpmtorch::p2g_mass_backward")
                 .call(cotangent(grads[0], s[2]), s[0], s[1], ctx->saved_data["origin"].toDoubleVector(),
                       ctx->saved_data["dx"].toDouble(), ctx->saved_data["res"].toIntVector(),
                       ctx->saved_data["order"].toInt());
    return with_nones({std::get<0>(g), std::get<1>(g)}, 4);
  }
};

Tensor p2g_mass_autograd(const Tensor& x, const Tensor& mass, Floats origin, double dx, Ints res, int64_t order) {
  return P2GMass::apply(x, mass, origin.vec(), dx, res.vec(), order);
}

// ------------------------------------------------------------------------------------------------ kirchhoff_stress

using StressSig = Tensor(const Tensor&, const Tensor&, const Tensor&, const Tensor&);
using StressBackwardSig = std::tuple<Tensor, Tensor, Tensor>(const Tensor&, const Tensor&, const Tensor&,
                                                             const Tensor&, const Tensor&);

struct Stress : torch::autograd::Function<Stress> {
  static Tensor forward(AutogradContext* ctx, const Tensor& F, const Tensor& mu, const Tensor& lam,
                        const Tensor& material) {
    at::AutoDispatchBelowADInplaceOrView below;
    auto tau = MPMTORCH_OP(StressSig, "mpmtorch::kirchhoff_stress").call(F, mu, lam, material);
    ctx->save_for_backward({F, mu, lam, material});
    return tau;
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto s = ctx->get_saved_variables();
    auto g = MPMTORCH_OP(StressBackwardSig, "mpmtorch::kirchhoff_stress_backward")
                 .call(cotangent(grads[0], s[0]), s[0], s[1], s[2], s[3]);
    return {std::get<0>(g), std::get<1>(g), std::get<2>(g), Tensor()};
  }
};

Tensor kirchhoff_stress_autograd(const Tensor& F, const Tensor& mu, const Tensor& lam, const Tensor& material) {
  return Stress::apply(F, mu, lam, material);
}

// ------------------------------------------------------------------------------------------------ substep

using SubstepSig = std::tuple<Tensor, Tensor, Tensor, Tensor>(const Tensor&, const Tensor&, const Tensor&,
                                                              const Tensor&, const Tensor&, const Tensor&,
                                                              const Tensor&, Floats, double, Ints, int64_t, double,
                                                              Floats, double, double, Ints, Ints, bool, int64_t);
using SubstepBackwardSig = std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor>(
    const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&,
    const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&, Floats, double, Ints,
    int64_t, double, Floats, double, double, Ints, Ints, bool, int64_t);

struct Substep : torch::autograd::Function<Substep> {
  static variable_list forward(AutogradContext* ctx, const Tensor& x, const Tensor& v, const Tensor& C,
                               const Tensor& F, const Tensor& stress, const Tensor& mass, const Tensor& vol,
                               std::vector<double> origin, double dx, std::vector<int64_t> res, int64_t order,
                               double dt, std::vector<double> gravity, double drag, double mass_threshold,
                               std::vector<int64_t> wall_kind, std::vector<int64_t> wall_band, bool clamp,
                               int64_t tiles) {
    at::AutoDispatchBelowADInplaceOrView below;
    auto out = MPMTORCH_OP(SubstepSig, "mpmtorch::substep")
                   .call(x, v, C, F, stress, mass, vol, origin, dx, res, order, dt, gravity, drag, mass_threshold,
                         wall_kind, wall_band, clamp, tiles);
    // v_new and C_new are the next step's inputs in a rollout, so saving them costs no memory.
    ctx->save_for_backward({x, v, C, F, stress, mass, vol, std::get<1>(out), std::get<2>(out)});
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
    return {std::get<0>(out), std::get<1>(out), std::get<2>(out), std::get<3>(out)};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto s = ctx->get_saved_variables();  // x, v, C, F, stress, mass, vol, v_new, C_new
    auto& d = ctx->saved_data;
    auto g = MPMTORCH_OP(SubstepBackwardSig, "mpmtorch::substep_backward")
                 .call(cotangent(grads[0], s[0]), cotangent(grads[1], s[1]), cotangent(grads[2], s[2]),
                       cotangent(grads[3], s[3]), s[7], s[8], s[0], s[1], s[2], s[3], s[4], s[5], s[6],
                       d["origin"].toDoubleVector(), d["dx"].toDouble(), d["res"].toIntVector(), d["order"].toInt(),
                       d["dt"].toDouble(), d["gravity"].toDoubleVector(), d["drag"].toDouble(),
                       d["mass_threshold"].toDouble(), d["wall_kind"].toIntVector(), d["wall_band"].toIntVector(),
                       d["clamp"].toBool(), d["tiles"].toInt());
    return with_nones({std::get<0>(g), std::get<1>(g), std::get<2>(g), std::get<3>(g), std::get<4>(g),
                       std::get<5>(g), std::get<6>(g)},
                      12);
  }
};

std::tuple<Tensor, Tensor, Tensor, Tensor> substep_autograd(
    const Tensor& x, const Tensor& v, const Tensor& C, const Tensor& F, const Tensor& stress, const Tensor& mass,
    const Tensor& vol, Floats origin, double dx, Ints res, int64_t order, double dt, Floats gravity, double drag,
    double mass_threshold, Ints wall_kind, Ints wall_band, bool clamp, int64_t tiles) {
  auto out = Substep::apply(x, v, C, F, stress, mass, vol, origin.vec(), dx, res.vec(), order, dt, gravity.vec(),
                            drag, mass_threshold, wall_kind.vec(), wall_band.vec(), clamp, tiles);
  return {out[0], out[1], out[2], out[3]};
}

// ------------------------------------------------------------------------------------------------ substep_elastic

using SubstepElasticSig = std::tuple<Tensor, Tensor, Tensor, Tensor>(
    const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&,
    const Tensor&, const Tensor&, Floats, double, Ints, int64_t, double, Floats, double, double, Ints, Ints, bool,
    int64_t);
using SubstepElasticBackwardSig = std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor>(
    const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&,
    const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&,
    const Tensor&, Floats, double, Ints, int64_t, double, Floats, double, double, Ints, Ints, bool, int64_t);

struct SubstepElastic : torch::autograd::Function<SubstepElastic> {
  static variable_list forward(AutogradContext* ctx, const Tensor& x, const Tensor& v, const Tensor& C,
                               const Tensor& F, const Tensor& mu, const Tensor& lam, const Tensor& material,
                               const Tensor& mass, const Tensor& vol, std::vector<double> origin, double dx,
                               std::vector<int64_t> res, int64_t order, double dt, std::vector<double> gravity,
                               double drag, double mass_threshold, std::vector<int64_t> wall_kind,
                               std::vector<int64_t> wall_band, bool clamp, int64_t tiles) {
    at::AutoDispatchBelowADInplaceOrView below;
    auto out = MPMTORCH_OP(SubstepElasticSig, "mpmtorch::substep_elastic")
                   .call(x, v, C, F, mu, lam, material, mass, vol, origin, dx, res, order, dt, gravity, drag,
                         mass_threshold, wall_kind, wall_band, clamp, tiles);
    // Per step only x, v, C, F are new (v_new and C_new are the next step's v and C; mu, lam, material, mass and
    // vol are the rollout's): 12 numbers per 2D particle-step, the stress is recomputed in the backward.
    ctx->save_for_backward({x, v, C, F, mu, lam, material, mass, vol, std::get<1>(out), std::get<2>(out)});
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
    return {std::get<0>(out), std::get<1>(out), std::get<2>(out), std::get<3>(out)};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto s = ctx->get_saved_variables();  // x, v, C, F, mu, lam, material, mass, vol, v_new, C_new
    auto& d = ctx->saved_data;
    auto g = MPMTORCH_OP(SubstepElasticBackwardSig, "mpmtorch::substep_elastic_backward")
                 .call(cotangent(grads[0], s[0]), cotangent(grads[1], s[1]), cotangent(grads[2], s[2]),
                       cotangent(grads[3], s[3]), s[9], s[10], s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8],
                       d["origin"].toDoubleVector(), d["dx"].toDouble(), d["res"].toIntVector(), d["order"].toInt(),
                       d["dt"].toDouble(), d["gravity"].toDoubleVector(), d["drag"].toDouble(),
                       d["mass_threshold"].toDouble(), d["wall_kind"].toIntVector(), d["wall_band"].toIntVector(),
                       d["clamp"].toBool(), d["tiles"].toInt());
    // Inputs: x, v, C, F, mu, lam, material (no gradient), mass, vol, then 12 non-tensor arguments.
    return with_nones({std::get<0>(g), std::get<1>(g), std::get<2>(g), std::get<3>(g), std::get<4>(g),
                       std::get<5>(g), Tensor(), std::get<6>(g), std::get<7>(g)},
                      12);
  }
};

std::tuple<Tensor, Tensor, Tensor, Tensor> substep_elastic_autograd(
    const Tensor& x, const Tensor& v, const Tensor& C, const Tensor& F, const Tensor& mu, const Tensor& lam,
    const Tensor& material, const Tensor& mass, const Tensor& vol, Floats origin, double dx, Ints res, int64_t order,
    double dt, Floats gravity, double drag, double mass_threshold, Ints wall_kind, Ints wall_band, bool clamp,
    int64_t tiles) {
  auto out = SubstepElastic::apply(x, v, C, F, mu, lam, material, mass, vol, origin.vec(), dx, res.vec(), order, dt,
                                   gravity.vec(), drag, mass_threshold, wall_kind.vec(), wall_band.vec(), clamp,
                                   tiles);
  return {out[0], out[1], out[2], out[3]};
}

}  // namespace

TORCH_LIBRARY_IMPL(mpmtorch, Autograd, m) {
  m.impl("p2g", &p2g_autograd);
  m.impl("g2p", &g2p_autograd);
  m.impl("p2g_mass", &p2g_mass_autograd);
  m.impl("kirchhoff_stress", &kirchhoff_stress_autograd);
  m.impl("substep", &substep_autograd);
  m.impl("substep_elastic", &substep_elastic_autograd);
}

}  // namespace mpmtorch
