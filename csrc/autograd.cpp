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

#include "substep_scalars.h"

namespace mpmtorch {
namespace {

using at::Tensor;
using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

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

// The four cotangents of (x', v', C', F'), zeros where autograd reached none.
std::tuple<Tensor, Tensor, Tensor, Tensor> substep_cotangents(const variable_list& grads,
                                                                const variable_list& saved) {
  return {cotangent(grads[0], saved[0]), cotangent(grads[1], saved[1]), cotangent(grads[2], saved[2]),
          cotangent(grads[3], saved[3])};
}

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
                               const SubstepScalars& a) {
    at::AutoDispatchBelowADInplaceOrView below;
    auto out = call_substep_op(MPMTORCH_OP(SubstepSig, "mpmtorch::substep"), a, x, v, C, F, stress, mass, vol);
    // v_new and C_new are the next step's inputs in a rollout, so saving them costs no memory.
    ctx->save_for_backward({x, v, C, F, stress, mass, vol, std::get<1>(out), std::get<2>(out)});
    a.save(ctx);
    return {std::get<0>(out), std::get<1>(out), std::get<2>(out), std::get<3>(out)};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto s = ctx->get_saved_variables();  // x, v, C, F, stress, mass, vol, v_new, C_new
    const auto [gx, gv, gC, gF] = substep_cotangents(grads, s);
    auto g = call_substep_op(MPMTORCH_OP(SubstepBackwardSig, "mpmtorch::substep_backward"), SubstepScalars::load(ctx),
                             gx, gv, gC, gF, s[7], s[8], s[0], s[1], s[2], s[3], s[4], s[5], s[6]);
    // Inputs: x, v, C, F, stress, mass, vol, the scalars.
    return {std::get<0>(g), std::get<1>(g), std::get<2>(g), std::get<3>(g), std::get<4>(g), std::get<5>(g),
            std::get<6>(g), Tensor()};
  }
};

std::tuple<Tensor, Tensor, Tensor, Tensor> substep_autograd(
    const Tensor& x, const Tensor& v, const Tensor& C, const Tensor& F, const Tensor& stress, const Tensor& mass,
    const Tensor& vol, Floats origin, double dx, Ints res, int64_t order, double dt, Floats gravity, double drag,
    double mass_threshold, Ints wall_kind, Ints wall_band, bool clamp, int64_t tiles) {
  auto out = Substep::apply(x, v, C, F, stress, mass, vol,
                            SubstepScalars::of(origin, dx, res, order, dt, gravity, drag, mass_threshold, wall_kind,
                                               wall_band, clamp, tiles));
  return {out[0], out[1], out[2], out[3]};
}

// ------------------------------------------------------------------------------------------------ substep_elastic

struct SubstepElastic : torch::autograd::Function<SubstepElastic> {
  static variable_list forward(AutogradContext* ctx, const Tensor& x, const Tensor& v, const Tensor& C,
                               const Tensor& F, const Tensor& mu, const Tensor& lam, const Tensor& material,
                               const Tensor& mass, const Tensor& vol, const SubstepScalars& a) {
    at::AutoDispatchBelowADInplaceOrView below;
    auto out = call_substep_op(MPMTORCH_OP(SubstepElasticSig, "mpmtorch::substep_elastic"), a, x, v, C, F, mu, lam,
                               material, mass, vol);
    // Per step only x, v, C, F are new (v_new and C_new are the next step's v and C; mu, lam, material, mass and
    // vol are the rollout's): 12 numbers per 2D particle-step, the stress is recomputed in the backward.
    ctx->save_for_backward({x, v, C, F, mu, lam, material, mass, vol, std::get<1>(out), std::get<2>(out)});
    a.save(ctx);
    return {std::get<0>(out), std::get<1>(out), std::get<2>(out), std::get<3>(out)};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto s = ctx->get_saved_variables();  // x, v, C, F, mu, lam, material, mass, vol, v_new, C_new
    const auto [gx, gv, gC, gF] = substep_cotangents(grads, s);
    auto g = call_substep_op(MPMTORCH_OP(SubstepElasticBackwardSig, "mpmtorch::substep_elastic_backward"),
                             SubstepScalars::load(ctx), gx, gv, gC, gF, s[9], s[10], s[0], s[1], s[2], s[3], s[4],
                             s[5], s[6], s[7], s[8]);
    // Inputs: x, v, C, F, mu, lam, material (no gradient), mass, vol, the scalars.
    return {std::get<0>(g), std::get<1>(g), std::get<2>(g), std::get<3>(g), std::get<4>(g), std::get<5>(g),
            Tensor(),       std::get<6>(g), std::get<7>(g), Tensor()};
  }
};

std::tuple<Tensor, Tensor, Tensor, Tensor> substep_elastic_autograd(
    const Tensor& x, const Tensor& v, const Tensor& C, const Tensor& F, const Tensor& mu, const Tensor& lam,
    const Tensor& material, const Tensor& mass, const Tensor& vol, Floats origin, double dx, Ints res, int64_t order,
    double dt, Floats gravity, double drag, double mass_threshold, Ints wall_kind, Ints wall_band, bool clamp,
    int64_t tiles) {
  auto out = SubstepElastic::apply(x, v, C, F, mu, lam, material, mass, vol,
                                   SubstepScalars::of(origin, dx, res, order, dt, gravity, drag, mass_threshold,
                                                      wall_kind, wall_band, clamp, tiles));
  return {out[0], out[1], out[2], out[3]};
}

// ------------------------------------------------------------------------------------------------ rollout_elastic

using RolloutElasticSig = std::tuple<Tensor, Tensor, Tensor, Tensor>(
    const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&,
    const Tensor&, const Tensor&, Floats, double, Ints, int64_t, double, Floats, double, double, Ints, Ints, bool,
    int64_t, int64_t);
using RolloutElasticBackwardSig = std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor>(
    const Tensor&, const Tensor&, const Tensor&, const Tensor&, at::TensorList, at::TensorList, at::TensorList,
    at::TensorList, const Tensor&, const Tensor&, const Tensor&, const Tensor&, const Tensor&, Floats, double, Ints,
    int64_t, double, Floats, double, double, Ints, Ints, bool, int64_t);

// One autograd node for `steps` steps. It keeps what the steps' nodes would (each step's x, v, C, F and the final
// v, C: 48 B per 2D particle-step in float32) and its backward runs the steps' backward ops in reverse.
struct RolloutElastic : torch::autograd::Function<RolloutElastic> {
  static variable_list forward(AutogradContext* ctx, const Tensor& x, const Tensor& v, const Tensor& C,
                               const Tensor& F, const Tensor& mu, const Tensor& lam, const Tensor& material,
                               const Tensor& mass, const Tensor& vol, const SubstepScalars& a, int64_t steps) {
    at::AutoDispatchBelowADInplaceOrView below;
    RolloutTrajectory t;
    auto out = rollout_elastic_steps(x, v, C, F, mu, lam, material, mass, vol, a, steps, &t);
    // Saved: mu, lam, material, mass, vol, then x[0..K), F[0..K), v[0..K], C[0..K].
    variable_list saved{mu, lam, material, mass, vol};
    saved.insert(saved.end(), t.x.begin(), t.x.end());
    saved.insert(saved.end(), t.F.begin(), t.F.end());
    saved.insert(saved.end(), t.v.begin(), t.v.end());
    saved.insert(saved.end(), t.C.begin(), t.C.end());
    ctx->save_for_backward(saved);
    ctx->saved_data["steps"] = steps;
    a.save(ctx);
    return {std::get<0>(out), std::get<1>(out), std::get<2>(out), std::get<3>(out)};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto s = ctx->get_saved_variables();
    const int64_t K = ctx->saved_data["steps"].toInt();
    if (K == 0) {  // the outputs were copies of the inputs
      return {grads[0], grads[1], grads[2], grads[3], Tensor(), Tensor(), Tensor(), Tensor(), Tensor(), Tensor(),
              Tensor()};
    }
    const auto first = s.begin() + 5;
    const std::vector<Tensor> xs(first, first + K), Fs(first + K, first + 2 * K), vs(first + 2 * K, first + 3 * K + 1),
        Cs(first + 3 * K + 1, first + 4 * K + 2);
    auto g = call_rollout_backward(ctx, cotangent(grads[0], xs[K - 1]), cotangent(grads[1], vs[K]),
                                   cotangent(grads[2], Cs[K]), cotangent(grads[3], Fs[K - 1]), xs, vs, Cs, Fs, s);
    // Inputs: x, v, C, F, mu, lam, material (no gradient), mass, vol, the scalars, steps.
    return {std::get<0>(g), std::get<1>(g), std::get<2>(g), std::get<3>(g), std::get<4>(g), std::get<5>(g),
            Tensor(),       std::get<6>(g), std::get<7>(g), Tensor(),       Tensor()};
  }

 private:
  static std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor> call_rollout_backward(
      AutogradContext* ctx, const Tensor& gx, const Tensor& gv, const Tensor& gC, const Tensor& gF,
      const std::vector<Tensor>& xs, const std::vector<Tensor>& vs, const std::vector<Tensor>& Cs,
      const std::vector<Tensor>& Fs, const variable_list& s) {
    const SubstepScalars a = SubstepScalars::load(ctx);
    return MPMTORCH_OP(RolloutElasticBackwardSig, "mpmtorch::rollout_elastic_backward")
        .call(gx, gv, gC, gF, xs, vs, Cs, Fs, s[0], s[1], s[2], s[3], s[4], a.origin, a.dx, a.res, a.order, a.dt,
              a.gravity, a.drag, a.mass_threshold, a.wall_kind, a.wall_band, a.clamp, a.tiles);
  }
};

std::tuple<Tensor, Tensor, Tensor, Tensor> rollout_elastic_autograd(
    const Tensor& x, const Tensor& v, const Tensor& C, const Tensor& F, const Tensor& mu, const Tensor& lam,
    const Tensor& material, const Tensor& mass, const Tensor& vol, Floats origin, double dx, Ints res, int64_t order,
    double dt, Floats gravity, double drag, double mass_threshold, Ints wall_kind, Ints wall_band, bool clamp,
    int64_t tiles, int64_t steps) {
  const bool records = torch::autograd::GradMode::is_enabled() &&
                       (x.requires_grad() || v.requires_grad() || C.requires_grad() || F.requires_grad() ||
                        mu.requires_grad() || lam.requires_grad() || mass.requires_grad() || vol.requires_grad());
  if (!records) {  // nothing to differentiate: the composite op, which keeps no trajectory
    at::AutoDispatchBelowADInplaceOrView below;
    return MPMTORCH_OP(RolloutElasticSig, "mpmtorch::rollout_elastic")
        .call(x, v, C, F, mu, lam, material, mass, vol, origin, dx, res, order, dt, gravity, drag, mass_threshold,
              wall_kind, wall_band, clamp, tiles, steps);
  }
  auto out = RolloutElastic::apply(x, v, C, F, mu, lam, material, mass, vol,
                                   SubstepScalars::of(origin, dx, res, order, dt, gravity, drag, mass_threshold,
                                                      wall_kind, wall_band, clamp, tiles),
                                   steps);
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
  m.impl("rollout_elastic", &rollout_elastic_autograd);
}

}  // namespace mpmtorch
