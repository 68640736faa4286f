// The multi-step rollout op: `steps` substep_elastic steps in one call, and its backward op. A rollout that calls it
// for a stretch of steps where nothing in Python acts between them (Simulator.rollout) pays the Python, dispatcher
// and autograd cost of one op per stretch instead of one per step: with 50 particles, a step's forward fell from
// 29-42 us to 9-12 us and its forward+backward from 79-108 us to 34-42 us (README, Speed).
// Composite (one registration for every backend): both ops call substep_elastic / substep_elastic_backward through
// the dispatcher, below autograd, so each backend's kernels serve them and the results are those kernels' bits.
#include <ATen/ATen.h>
#include <torch/library.h>

#include <string>
#include <tuple>

#include "substep_scalars.h"

namespace mpmtorch {

namespace {

void check_steps(const char* op, int64_t steps) {
  TORCH_CHECK_VALUE(steps >= 0, op, ": steps must be >= 0, got ", steps);
}

// Re-raises a step's error (a ValueError naming the particle and the argument; the per-thread status keeps its
// fields for the ops layer) with the step it happened at.
[[noreturn]] void raise_at_step(const char* op, int64_t k, int64_t steps, const c10::ValueError& e) {
  TORCH_CHECK_VALUE(false, op, ": step ", k, " of ", steps, ": ", e.what_without_backtrace());
}

}  // namespace

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> rollout_elastic_steps(
    const at::Tensor& x, const at::Tensor& v, const at::Tensor& C, const at::Tensor& F, const at::Tensor& mu,
    const at::Tensor& lam, const at::Tensor& material, const at::Tensor& mass, const at::Tensor& vol,
    const SubstepScalars& a, int64_t steps, RolloutTrajectory* keep) {
  const char* op = "mpmtorch.rollout_elastic";
  check_steps(op, steps);
  // The steps' ops run below autograd (the calling op is the autograd node): otherwise each would pass through the
  // autograd fallback, which boxes its 21 arguments.
  at::AutoDispatchBelowADInplaceOrView below;
  // Outputs never alias inputs (the op contract), also for steps = 0.
  if (steps == 0) return {x.clone(), v.clone(), C.clone(), F.clone()};
  const auto& substep = MPMTORCH_OP(SubstepElasticSig, "mpmtorch::substep_elastic");
  at::Tensor xk = x, vk = v, Ck = C, Fk = F;
  if (keep != nullptr) {
    for (auto* list : {&keep->x, &keep->v, &keep->C, &keep->F}) list->reserve(steps + 1);
  }
  for (int64_t k = 0; k < steps; ++k) {
    if (keep != nullptr) {
      keep->x.push_back(xk);
      keep->v.push_back(vk);
      keep->C.push_back(Ck);
      keep->F.push_back(Fk);
    }
    try {
      std::tie(xk, vk, Ck, Fk) = call_substep_op(substep, a, xk, vk, Ck, Fk, mu, lam, material, mass, vol);
    } catch (const c10::ValueError& e) {
      raise_at_step(op, k, steps, e);
    }
  }
  if (keep != nullptr) {
    keep->v.push_back(vk);
    keep->C.push_back(Ck);
  }
  return {xk, vk, Ck, Fk};
}

namespace {

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> rollout_elastic(
    const at::Tensor& x, const at::Tensor& v, const at::Tensor& C, const at::Tensor& F, const at::Tensor& mu,
    const at::Tensor& lam, const at::Tensor& material, const at::Tensor& mass, const at::Tensor& vol, Floats origin,
    double dx, Ints res, int64_t order, double dt, Floats gravity, double drag, double mass_threshold, Ints wall_kind,
    Ints wall_band, bool clamp, int64_t tiles, int64_t steps) {
  return rollout_elastic_steps(x, v, C, F, mu, lam, material, mass, vol,
                               SubstepScalars::of(origin, dx, res, order, dt, gravity, drag, mass_threshold,
                                                  wall_kind, wall_band, clamp, tiles),
                               steps, nullptr);
}

// The steps' backward ops in reverse order. dL/dmu, dL/dlam, dL/dmass and dL/dvol sum the steps' contributions from
// the last step back, the order in which autograd sums them over one node per step: the same bits as per-step ops.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>
rollout_elastic_backward(const at::Tensor& grad_x, const at::Tensor& grad_v, const at::Tensor& grad_C,
                         const at::Tensor& grad_F, at::TensorList xs, at::TensorList vs, at::TensorList Cs,
                         at::TensorList Fs, const at::Tensor& mu, const at::Tensor& lam, const at::Tensor& material,
                         const at::Tensor& mass, const at::Tensor& vol, Floats origin, double dx, Ints res,
                         int64_t order, double dt, Floats gravity, double drag, double mass_threshold,
                         Ints wall_kind, Ints wall_band, bool clamp, int64_t tiles) {
  const char* op = "mpmtorch.rollout_elastic_backward";
  const int64_t steps = static_cast<int64_t>(xs.size());
  TORCH_CHECK_VALUE(static_cast<int64_t>(Fs.size()) == steps && static_cast<int64_t>(vs.size()) == steps + 1 &&
                        static_cast<int64_t>(Cs.size()) == steps + 1,
                    op, ": the trajectory must hold each step's x and F (", steps, " each) and each step's v and C ",
                    "plus the final ones (", steps + 1, " each), got ", xs.size(), " x, ", Fs.size(), " F, ",
                    vs.size(), " v and ", Cs.size(), " C");
  const SubstepScalars a =
      SubstepScalars::of(origin, dx, res, order, dt, gravity, drag, mass_threshold, wall_kind, wall_band, clamp, tiles);
  const auto& backward = MPMTORCH_OP(SubstepElasticBackwardSig, "mpmtorch::substep_elastic_backward");
  at::AutoDispatchBelowADInplaceOrView below;  // as in rollout_elastic_steps
  at::Tensor gx = grad_x.contiguous(), gv = grad_v.contiguous(), gC = grad_C.contiguous(), gF = grad_F.contiguous();
  if (steps == 0) {
    return {gx.clone(), gv.clone(), gC.clone(), gF.clone(), at::zeros_like(mu), at::zeros_like(lam),
            at::zeros_like(mass), at::zeros_like(vol)};
  }
  at::Tensor gmu, glam, gmass, gvol;
  for (int64_t k = steps - 1; k >= 0; --k) {
    at::Tensor gmu_k, glam_k, gmass_k, gvol_k;
    try {
      std::tie(gx, gv, gC, gF, gmu_k, glam_k, gmass_k, gvol_k) = call_substep_op(
          backward, a, gx, gv, gC, gF, vs[k + 1], Cs[k + 1], xs[k], vs[k], Cs[k], Fs[k], mu, lam, material, mass, vol);
    } catch (const c10::ValueError& e) {
      raise_at_step(op, k, steps, e);
    }
    if (k == steps - 1) {
      gmu = gmu_k, glam = glam_k, gmass = gmass_k, gvol = gvol_k;  // the backward op's own outputs: added to in place
    } else {
      gmu.add_(gmu_k), glam.add_(glam_k), gmass.add_(gmass_k), gvol.add_(gvol_k);
    }
  }
  return {gx, gv, gC, gF, gmu, glam, gmass, gvol};
}

}  // namespace
}  // namespace mpmtorch

TORCH_LIBRARY_IMPL(mpmtorch, CompositeExplicitAutograd, m) {
  m.impl("rollout_elastic", &mpmtorch::rollout_elastic);
  m.impl("rollout_elastic_backward", &mpmtorch::rollout_elastic_backward);
}
