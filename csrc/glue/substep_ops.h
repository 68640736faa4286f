// The fused substep op and its backward op, written once for every backend (see transfer_ops.h for the pattern).
//
// Backend policy B provides:
//   B::guard(x)
//   B::substep<T, D, O>(x, in, F, g, gp, dt, clamp, out) -> Status
//   B::substep_backward<T, D, O>(x, in, F, g, gp, dt, clamp, gin, v_new, C_new, out, gF) -> Status
//   B::kFusedStress, and where true B::substep_elastic<T, D, O>(x, in, F, elastic, g, gp, dt, clamp, out) and
//   B::substep_elastic_backward<T, D, O>(x, in, F, elastic, g, gp, dt, clamp, gin, v_new, C_new, out, gF, egrads)
//   (in.tau null: the stress is the built-in materials' of F, evaluated in the kernel)
// with `out` / `gF` zero-initialised for the backward unless B::kWritesEveryOutput (then uninitialised: B writes
// every element). The forward reports a non-finite output as kNonFiniteOutput with the particle index; which output
// (v', C' or F') is decided here, once (name_non_finite_output).
#pragma once

#include <ATen/ATen.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/library.h>

#include <tuple>

#include "transfer_ops.h"

namespace mpmtorch {

// The substep's non-tensor arguments, checked once for both ops (the schema's grid, grid-update and clamp groups).
struct SubstepArgs {
  c10::ArrayRef<double> origin;
  double dx;
  c10::ArrayRef<int64_t> res;
  int64_t order;
  double dt;
  c10::ArrayRef<double> gravity;
  double drag;
  double mass_threshold;
  c10::ArrayRef<int64_t> wall_kind;
  c10::ArrayRef<int64_t> wall_band;
  bool clamp;
  int64_t tiles;  // independent scenes laid back to back along axis 0 (res[0] / tiles nodes each); 1: one scene

  void check(const char* op, int64_t D) const {
    check_grid_args(op, origin, dx, res, order, D);
    check_grid_update_args(op, D, dt, gravity, drag, mass_threshold, wall_kind, wall_band);
    TORCH_CHECK_VALUE(tiles >= 1 && res[0] % tiles == 0 && res[0] / tiles >= order + 1, op,
                      ": tiles must be >= 1 and divide res[0] into scenes of at least ", order + 1,
                      " nodes (the stencil width), got tiles ", tiles, " with res ", res);
  }
  template <typename T, int D>
  GridUpdateParams<T, D> grid_update() const {
    return make_grid_update_params<T, D>(dt, gravity, drag, mass_threshold, wall_kind, wall_band, res, tiles);
  }
  template <typename T, int D>
  GridSpec<T, D> grid(const char* op) const {
    GridSpec<T, D> g = make_grid_spec<T, D>(op, origin, dx, res);
    if (tiles > 1) g.tile_rows = res[0] / tiles;
    return g;
  }
};

// With tiled scenes, every particle's stencil must lie inside one tile along axis 0: a stencil across a tile face
// would couple two scenes. The kernels check the whole grid; this checks the tiles, computing the stencil's base node
// as the kernels' Stencil::build does (in T), and raises the out-of-grid status of the first such particle.
// Positions outside the whole grid or not finite are left to the kernels, which name them.
template <typename T, int Order>
int64_t first_across_tiles(const T* x, int64_t n, int64_t D, T origin0, T inv_dx, int64_t res0, int64_t rows) {
  for (int64_t p = 0; p < n; ++p) {
    const T xi = (x[p * D] - origin0) * inv_dx;
    if (!(xi >= T(0) && xi < T(res0))) continue;
    int64_t in_tile = BSpline<Order>::base(xi) % rows;
    if (in_tile < 0) in_tile += rows;
    if (in_tile > rows - BSpline<Order>::kWidth) return p;
  }
  return -1;
}

template <typename T, int Order>
void check_tiles(const char* op, const SubstepArgs& a, const at::Tensor& x) {
  if (a.tiles == 1 || x.size(0) == 0) return;
  const int64_t rows = a.res[0] / a.tiles, D = x.size(1);
  const T origin0 = static_cast<T>(a.origin[0]), inv_dx = static_cast<T>(1.0 / a.dx);
  int64_t bad = -1;
  if (x.is_cpu()) {
    bad = first_across_tiles<T, Order>(x.data_ptr<T>(), x.size(0), D, origin0, inv_dx, a.res[0], rows);
  } else {  // the same rule in tensor ops, on the device (one host read)
    const at::Tensor xi = (x.select(1, 0) - origin0) * inv_dx;
    const at::Tensor base = Order == 2 ? at::floor(xi - 0.5) : at::floor(xi) - 1.0;
    const at::Tensor in_grid = (xi >= 0) & (xi < static_cast<double>(a.res[0]));
    const at::Tensor across = in_grid & (at::remainder(base, static_cast<double>(rows)) >
                                         static_cast<double>(rows - BSpline<Order>::kWidth));
    if (across.any().item<bool>()) bad = at::argmax(across.to(at::kByte)).item<int64_t>();
  }
  if (bad >= 0) raise_status(op, Status::at(StatusKind::kOutOfGrid, StatusArg::kX, bad), x);
}

inline void check_substep_inputs(const char* op, const at::Tensor& x, const at::Tensor& v, const at::Tensor& C,
                                 const at::Tensor& F, const at::Tensor& tau, const at::Tensor& m,
                                 const at::Tensor& vol, int64_t D) {
  check_transfer_inputs(op, x, v, C, tau, m, vol, D);
  check_particles(op, "F", F, x.size(0), {D, D}, x);
}

// substep_elastic's inputs: the substep's without a stress, and the built-in materials' (checked as the stress op
// checks them).
inline void check_substep_elastic_inputs(const char* op, const at::Tensor& x, const at::Tensor& v,
                                         const at::Tensor& C, const at::Tensor& F, const at::Tensor& mu,
                                         const at::Tensor& lam, const at::Tensor& material, const at::Tensor& m,
                                         const at::Tensor& vol, int64_t D) {
  check_substep_inputs(op, x, v, C, F, F, m, vol, D);  // F stands in for the stress: the same [N, D, D] rule
  check_material_inputs(op, F, mu, lam, material);
}

// The backward ops' cotangents of (x', v', C', F'), made contiguous, and the forward's v', C' they read: checked
// once for both backward ops.
struct SubstepCotangents {
  at::Tensor x, v, C, F;

  template <typename T, int D>
  SubstepGradsIn<T, D> grads_in() const {
    return {x.data_ptr<T>(), v.data_ptr<T>(), C.data_ptr<T>(), F.data_ptr<T>()};
  }
};

inline SubstepCotangents check_substep_cotangents(const char* op, const at::Tensor& grad_x_new,
                                                  const at::Tensor& grad_v_new, const at::Tensor& grad_C_new,
                                                  const at::Tensor& grad_F_new, const at::Tensor& v_new,
                                                  const at::Tensor& C_new, const at::Tensor& x, int64_t D) {
  const int64_t n = x.size(0);
  SubstepCotangents c{grad_x_new.contiguous(), grad_v_new.contiguous(), grad_C_new.contiguous(),
                      grad_F_new.contiguous()};
  check_particles(op, "grad_x_new", c.x, n, {D}, x);
  check_particles(op, "grad_v_new", c.v, n, {D}, x);
  check_particles(op, "grad_C_new", c.C, n, {D, D}, x);
  check_particles(op, "grad_F_new", c.F, n, {D, D}, x);
  check_particles(op, "v_new", v_new, n, {D}, x);
  check_particles(op, "C_new", C_new, n, {D, D}, x);
  return c;
}

// A forward kernel reports a non-finite output with the particle only; which output it was is named here: v' first,
// since x' = x + dt v' and F' = (I + dt C') F inherit a bad v' or C'.
inline void name_non_finite_output(Status& st, const at::Tensor& v_new, const at::Tensor& C_new) {
  if (st.kind != StatusKind::kNonFiniteOutput) return;
  const int64_t p = st.index;
  st.argument = !v_new[p].isfinite().all().item<bool>()   ? StatusArg::kVNew
                : !C_new[p].isfinite().all().item<bool>() ? StatusArg::kCNew
                                                          : StatusArg::kFNew;
}

template <typename T>
ElasticInputs<T> elastic_inputs(const at::Tensor& mu, const at::Tensor& lam, const at::Tensor& material) {
  return {mu.data_ptr<T>(), lam.data_ptr<T>(), material.data_ptr<int32_t>()};
}

// The tensor an op's error names for a status argument (the stress's F or material ids; x otherwise).
inline const at::Tensor& status_tensor(const Status& st, const at::Tensor& x, const at::Tensor& F,
                                       const at::Tensor& material) {
  return st.argument == StatusArg::kF ? F : st.argument == StatusArg::kMaterial ? material : x;
}

// The stress op and its backward through the dispatcher (below autograd: the calling op's backend kernels), for a
// backend without a fused substep_elastic kernel (B::kFusedStress false).
inline at::Tensor call_stress(const at::Tensor& F, const at::Tensor& mu, const at::Tensor& lam,
                              const at::Tensor& material) {
  static const auto op = c10::Dispatcher::singleton()
                             .findSchemaOrThrow("mpmtorch::kirchhoff_stress", "")
                             .typed<at::Tensor(const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                               const at::Tensor&)>();
  return op.call(F, mu, lam, material);
}

inline std::tuple<at::Tensor, at::Tensor, at::Tensor> call_stress_backward(const at::Tensor& grad_tau,
                                                                           const at::Tensor& F, const at::Tensor& mu,
                                                                           const at::Tensor& lam,
                                                                           const at::Tensor& material) {
  static const auto op = c10::Dispatcher::singleton()
                             .findSchemaOrThrow("mpmtorch::kirchhoff_stress_backward", "")
                             .typed<std::tuple<at::Tensor, at::Tensor, at::Tensor>(
                                 const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                 const at::Tensor&)>();
  return op.call(grad_tau, F, mu, lam, material);
}

template <typename B>
struct SubstepOps {
  static std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> substep(
      const at::Tensor& x, const at::Tensor& v, const at::Tensor& C, const at::Tensor& F, const at::Tensor& stress,
      const at::Tensor& mass, const at::Tensor& vol, c10::ArrayRef<double> origin, double dx,
      c10::ArrayRef<int64_t> res, int64_t order, double dt, c10::ArrayRef<double> gravity, double drag,
      double mass_threshold, c10::ArrayRef<int64_t> wall_kind, c10::ArrayRef<int64_t> wall_band, bool clamp,
      int64_t tiles) {
    const char* op = "mpmtorch.substep";
    thread_status() = Status{};
    const SubstepArgs a{origin, dx, res, order, dt, gravity, drag, mass_threshold, wall_kind, wall_band, clamp, tiles};
    const int64_t D = check_positions(op, x);
    check_substep_inputs(op, x, v, C, F, stress, mass, vol, D);
    a.check(op, D);
    const auto guard = B::guard(x);
    at::Tensor x_new = B::empty_like(x), v_new = B::empty_like(v), C_new = B::empty_like(C),
               F_new = B::empty_like(F);
    if (x.size(0) == 0) return {x_new, v_new, C_new, F_new};
    dispatch_kernel(op, D, order, x.scalar_type(), [&](auto types) {
      using T = typename decltype(types)::scalar_t;
      constexpr int kD = decltype(types)::kD, kO = decltype(types)::kO;
      check_tiles<T, kO>(op, a, x);
      const auto g = a.template grid<T, kD>(op);
      const SubstepOutputs<T, kD> out{x_new.data_ptr<T>(), v_new.data_ptr<T>(), C_new.data_ptr<T>(),
                                      F_new.data_ptr<T>()};
      Status st = allocate(op, [&] {
        return B::template substep<T, kD, kO>(x, particle_inputs<T, kD>(x, v, C, stress, mass, vol),
                                              F.data_ptr<T>(), g, a.template grid_update<T, kD>(),
                                              static_cast<T>(dt), clamp, out);
      });
      name_non_finite_output(st, v_new, C_new);
      raise_if_failed(op, st, x);
    });
    return {x_new, v_new, C_new, F_new};
  }

  static std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>
  substep_backward(const at::Tensor& grad_x_new, const at::Tensor& grad_v_new, const at::Tensor& grad_C_new,
                   const at::Tensor& grad_F_new, const at::Tensor& v_new, const at::Tensor& C_new, const at::Tensor& x,
                   const at::Tensor& v, const at::Tensor& C, const at::Tensor& F, const at::Tensor& stress,
                   const at::Tensor& mass, const at::Tensor& vol, c10::ArrayRef<double> origin, double dx,
                   c10::ArrayRef<int64_t> res, int64_t order, double dt, c10::ArrayRef<double> gravity, double drag,
                   double mass_threshold, c10::ArrayRef<int64_t> wall_kind, c10::ArrayRef<int64_t> wall_band,
                   bool clamp, int64_t tiles) {
    const char* op = "mpmtorch.substep_backward";
    thread_status() = Status{};
    const SubstepArgs a{origin, dx, res, order, dt, gravity, drag, mass_threshold, wall_kind, wall_band, clamp, tiles};
    const int64_t D = check_positions(op, x);
    check_substep_inputs(op, x, v, C, F, stress, mass, vol, D);
    a.check(op, D);
    const int64_t n = x.size(0);
    const SubstepCotangents cot =
        check_substep_cotangents(op, grad_x_new, grad_v_new, grad_C_new, grad_F_new, v_new, C_new, x, D);
    const auto guard = B::guard(x);
    at::Tensor gx = output_like<B>(x), gv = output_like<B>(v), gC = output_like<B>(C), gF = output_like<B>(F),
         gtau = output_like<B>(stress), gm = output_like<B>(mass), gvol = output_like<B>(vol);
    if (n == 0) return {gx, gv, gC, gF, gtau, gm, gvol};
    dispatch_kernel(op, D, order, x.scalar_type(), [&](auto types) {
      using T = typename decltype(types)::scalar_t;
      constexpr int kD = decltype(types)::kD, kO = decltype(types)::kO;
      check_tiles<T, kO>(op, a, x);
      const auto g = a.template grid<T, kD>(op);
      const SubstepGradsIn<T, kD> gin = cot.template grads_in<T, kD>();
      const P2GGrads<T, kD> out{gx.data_ptr<T>(),   gv.data_ptr<T>(), gC.data_ptr<T>(),
                                gtau.data_ptr<T>(), gm.data_ptr<T>(), gvol.data_ptr<T>()};
      const Status st = allocate(op, [&] {
        return B::template substep_backward<T, kD, kO>(
            x, particle_inputs<T, kD>(x, v, C, stress, mass, vol), F.data_ptr<T>(), g,
            a.template grid_update<T, kD>(), static_cast<T>(dt), clamp, gin, v_new.data_ptr<T>(),
            C_new.data_ptr<T>(), out, gF.data_ptr<T>());
      });
      raise_if_failed(op, st, x);
    });
    return {gx, gv, gC, gF, gtau, gm, gvol};
  }

  // substep with the built-in materials' stress of F (mpmtorch/material.h) in place of a stress tensor. With
  // B::kFusedStress the stress is evaluated inside B's substep kernel; otherwise the stress op's and the substep op's
  // kernels run one after the other (the same results).
  static std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> substep_elastic(
      const at::Tensor& x, const at::Tensor& v, const at::Tensor& C, const at::Tensor& F, const at::Tensor& mu,
      const at::Tensor& lam, const at::Tensor& material, const at::Tensor& mass, const at::Tensor& vol,
      c10::ArrayRef<double> origin, double dx, c10::ArrayRef<int64_t> res, int64_t order, double dt,
      c10::ArrayRef<double> gravity, double drag, double mass_threshold, c10::ArrayRef<int64_t> wall_kind,
      c10::ArrayRef<int64_t> wall_band, bool clamp, int64_t tiles) {
    const char* op = "mpmtorch.substep_elastic";
    thread_status() = Status{};
    const SubstepArgs a{origin, dx, res, order, dt, gravity, drag, mass_threshold, wall_kind, wall_band, clamp, tiles};
    const int64_t D = check_positions(op, x);
    check_substep_elastic_inputs(op, x, v, C, F, mu, lam, material, mass, vol, D);
    a.check(op, D);
    if constexpr (!B::kFusedStress) {
      return substep(x, v, C, F, call_stress(F, mu, lam, material), mass, vol, origin, dx, res, order, dt, gravity,
                     drag, mass_threshold, wall_kind, wall_band, clamp, tiles);
    } else {
      const auto guard = B::guard(x);
      at::Tensor x_new = B::empty_like(x), v_new = B::empty_like(v), C_new = B::empty_like(C),
                 F_new = B::empty_like(F);
      if (x.size(0) == 0) return {x_new, v_new, C_new, F_new};
      dispatch_kernel(op, D, order, x.scalar_type(), [&](auto types) {
        using T = typename decltype(types)::scalar_t;
        constexpr int kD = decltype(types)::kD, kO = decltype(types)::kO;
        check_tiles<T, kO>(op, a, x);
        const auto g = a.template grid<T, kD>(op);
        const SubstepOutputs<T, kD> out{x_new.data_ptr<T>(), v_new.data_ptr<T>(), C_new.data_ptr<T>(),
                                        F_new.data_ptr<T>()};
        ParticleInputs<T, kD> in = particle_inputs<T, kD>(x, v, C, F, mass, vol);
        in.tau = nullptr;  // evaluated from F in the kernel
        Status st = allocate(op, [&] {
          return B::template substep_elastic<T, kD, kO>(x, in, F.data_ptr<T>(), elastic_inputs<T>(mu, lam, material),
                                                        g, a.template grid_update<T, kD>(), static_cast<T>(dt),
                                                        clamp, out);
        });
        name_non_finite_output(st, v_new, C_new);
        raise_if_failed(op, st, status_tensor(st, x, F, material));
      });
      return {x_new, v_new, C_new, F_new};
    }
  }

  // The backward of substep_elastic: (dL/dx, dL/dv, dL/dC, dL/dF, dL/dmu, dL/dlam, dL/dmass, dL/dvol); dL/dF sums
  // the F update's and the stress's pull-backs.
  static std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>
  substep_elastic_backward(const at::Tensor& grad_x_new, const at::Tensor& grad_v_new, const at::Tensor& grad_C_new,
                           const at::Tensor& grad_F_new, const at::Tensor& v_new, const at::Tensor& C_new,
                           const at::Tensor& x, const at::Tensor& v, const at::Tensor& C, const at::Tensor& F,
                           const at::Tensor& mu, const at::Tensor& lam, const at::Tensor& material,
                           const at::Tensor& mass, const at::Tensor& vol, c10::ArrayRef<double> origin, double dx,
                           c10::ArrayRef<int64_t> res, int64_t order, double dt, c10::ArrayRef<double> gravity,
                           double drag, double mass_threshold, c10::ArrayRef<int64_t> wall_kind,
                           c10::ArrayRef<int64_t> wall_band, bool clamp, int64_t tiles) {
    const char* op = "mpmtorch.substep_elastic_backward";
    thread_status() = Status{};
    const SubstepArgs a{origin, dx, res, order, dt, gravity, drag, mass_threshold, wall_kind, wall_band, clamp, tiles};
    const int64_t D = check_positions(op, x);
    check_substep_elastic_inputs(op, x, v, C, F, mu, lam, material, mass, vol, D);
    a.check(op, D);
    if constexpr (!B::kFusedStress) {
      const at::Tensor tau = call_stress(F, mu, lam, material);
      auto [gx, gv, gC, gF, gtau, gm, gvol] =
          substep_backward(grad_x_new, grad_v_new, grad_C_new, grad_F_new, v_new, C_new, x, v, C, F, tau, mass, vol,
                           origin, dx, res, order, dt, gravity, drag, mass_threshold, wall_kind, wall_band, clamp,
                           tiles);
      auto [gF_stress, gmu, glam] = call_stress_backward(gtau, F, mu, lam, material);
      return {gx, gv, gC, gF + gF_stress, gmu, glam, gm, gvol};
    } else {
      const int64_t n = x.size(0);
      const SubstepCotangents cot =
          check_substep_cotangents(op, grad_x_new, grad_v_new, grad_C_new, grad_F_new, v_new, C_new, x, D);
      const auto guard = B::guard(x);
      at::Tensor gx = output_like<B>(x), gv = output_like<B>(v), gC = output_like<B>(C), gF = output_like<B>(F),
                 gmu = output_like<B>(mu), glam = output_like<B>(lam), gm = output_like<B>(mass),
                 gvol = output_like<B>(vol);
      if (n == 0) return {gx, gv, gC, gF, gmu, glam, gm, gvol};
      dispatch_kernel(op, D, order, x.scalar_type(), [&](auto types) {
        using T = typename decltype(types)::scalar_t;
        constexpr int kD = decltype(types)::kD, kO = decltype(types)::kO;
        check_tiles<T, kO>(op, a, x);
        const auto g = a.template grid<T, kD>(op);
        const SubstepGradsIn<T, kD> gin = cot.template grads_in<T, kD>();
        const P2GGrads<T, kD> out{gx.data_ptr<T>(), gv.data_ptr<T>(), gC.data_ptr<T>(),
                                  nullptr,          gm.data_ptr<T>(), gvol.data_ptr<T>()};
        ParticleInputs<T, kD> in = particle_inputs<T, kD>(x, v, C, F, mass, vol);
        in.tau = nullptr;
        const Status st = allocate(op, [&] {
          return B::template substep_elastic_backward<T, kD, kO>(
              x, in, F.data_ptr<T>(), elastic_inputs<T>(mu, lam, material), g, a.template grid_update<T, kD>(),
              static_cast<T>(dt), clamp, gin, v_new.data_ptr<T>(), C_new.data_ptr<T>(), out, gF.data_ptr<T>(),
              ElasticGrads<T>{gmu.data_ptr<T>(), glam.data_ptr<T>()});
        });
        raise_if_failed(op, st, status_tensor(st, x, F, material));
      });
      return {gx, gv, gC, gF, gmu, glam, gm, gvol};
    }
  }

  static void register_impls(torch::Library& m) {
    m.impl("substep", &substep);
    m.impl("substep_backward", &substep_backward);
    m.impl("substep_elastic", &substep_elastic);
    m.impl("substep_elastic_backward", &substep_elastic_backward);
  }
};

}  // namespace mpmtorch
