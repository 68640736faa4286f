// Torch-side glue shared by the CPU and CUDA kernel files: turning op arguments into the plain parameter structs
// of the device math, compile-time dispatch over dimension and spline order, and the checks every kernel repeats.
// Python (mpmtorch/ops/functions.py) validates user input with friendlier messages first; these checks guard direct calls
// of torch.ops.mpmtorch.* so a bad call is an error, never an out-of-bounds access.
#pragma once

#include <ATen/ATen.h>
#include <ATen/Dispatch.h>

#include <new>
#include <string>
#include <type_traits>

#include "mpmtorch/bspline.h"
#include "mpmtorch/grid_update.h"
#include "op_status.h"

namespace mpmtorch {

// A kernel output shaped like t: uninitialised (B::empty_like) where backend B writes every element of its outputs
// (B::kWritesEveryOutput), zeros otherwise.
template <typename B>
at::Tensor output_like(const at::Tensor& t) {
  return B::kWritesEveryOutput ? B::empty_like(t) : at::zeros_like(t);
}

template <typename T, int D>
GridSpec<T, D> make_grid_spec(const char* op, c10::ArrayRef<double> origin, double dx, c10::ArrayRef<int64_t> res) {
  TORCH_CHECK_VALUE(static_cast<int>(origin.size()) == D, op, ": origin must have ", D, " entries, got ",
                    origin.size());
  TORCH_CHECK_VALUE(static_cast<int>(res.size()) == D, op, ": res must have ", D, " entries, got ", res.size());
  TORCH_CHECK_VALUE(dx > 0 && std::isfinite(dx), op, ": dx must be a positive finite number, got ", dx);
  GridSpec<T, D> g;
  for (int a = 0; a < D; ++a) {
    g.origin[a] = static_cast<T>(origin[a]);
    g.res[a] = res[a];
  }
  g.dx = static_cast<T>(dx);
  g.inv_dx = static_cast<T>(1.0 / dx);
  return g;
}

// The grid-update arguments of the substep ops, checked for any dimension (the same words as the Python wrappers).
inline void check_grid_update_args(const char* op, int64_t D, double dt, c10::ArrayRef<double> gravity, double drag,
                                   double mass_threshold, c10::ArrayRef<int64_t> wall_kind,
                                   c10::ArrayRef<int64_t> wall_band) {
  TORCH_CHECK_VALUE(dt >= 0 && std::isfinite(dt), op, ": dt must be a finite number >= 0, got ", dt);
  TORCH_CHECK_VALUE(static_cast<int64_t>(gravity.size()) == D, op, ": gravity must have ", D, " entries, got ",
                    gravity.size());
  for (double g : gravity) TORCH_CHECK_VALUE(std::isfinite(g), op, ": gravity must be finite, got ", gravity);
  TORCH_CHECK_VALUE(0 <= dt * drag && dt * drag < 1, op, ": drag must satisfy 0 <= dt * drag < 1, got drag ", drag,
                    " with dt ", dt);
  TORCH_CHECK_VALUE(mass_threshold >= 0, op, ": mass_threshold must be a number >= 0, got ", mass_threshold);
  TORCH_CHECK_VALUE(static_cast<int64_t>(wall_kind.size()) == 2 * D, op, ": wall_kind must have ", 2 * D,
                    " entries (low, high per axis), got ", wall_kind.size());
  TORCH_CHECK_VALUE(static_cast<int64_t>(wall_band.size()) == 2 * D, op, ": wall_band must have ", 2 * D,
                    " entries, got ", wall_band.size());
  for (int64_t kind : wall_kind)
    TORCH_CHECK_VALUE(kind >= kWallNone && kind <= kWallSticky, op, ": wall_kind entries must be 0 (none), ",
                      "1 (slip) or 2 (sticky), got ", wall_kind);
  for (int64_t band : wall_band)
    TORCH_CHECK_VALUE(band >= 0, op, ": wall_band entries must be >= 0 (whole nodes), got ", wall_band);
}

// The device-math struct of grid-update arguments checked by check_grid_update_args.
template <typename T, int D>
GridUpdateParams<T, D> make_grid_update_params(double dt, c10::ArrayRef<double> gravity, double drag,
                                               double mass_threshold, c10::ArrayRef<int64_t> wall_kind,
                                               c10::ArrayRef<int64_t> wall_band, c10::ArrayRef<int64_t> res,
                                               int64_t tiles = 1) {
  GridUpdateParams<T, D> p;
  p.tile_rows = res[0] / tiles;
  p.dt = static_cast<T>(dt);
  p.damping = static_cast<T>(1.0 - dt * drag);
  p.mass_threshold = static_cast<T>(mass_threshold);
  for (int a = 0; a < D; ++a) {
    p.gravity[a] = static_cast<T>(gravity[a]);
    p.res[a] = res[a];
    for (int side = 0; side < 2; ++side) {
      p.wall_kind[a][side] = static_cast<int32_t>(wall_kind[2 * a + side]);
      p.wall_band[a][side] = wall_band[2 * a + side];
    }
  }
  return p;
}

// The largest grid an op accepts, in nodes (1024^3, or 32768^2): above what the CPU kernels' scratch grids fit in
// memory, and small enough that nodes * D * sizeof(double) cannot overflow int64 anywhere.
constexpr int64_t kMaxGridNodes = int64_t(1) << 30;

// Grid arguments of an op, checked before anything is allocated (and also for N = 0). res may be empty for ops that
// read the resolution off a grid tensor.
inline void check_grid_args(const char* op, c10::ArrayRef<double> origin, double dx, c10::ArrayRef<int64_t> res,
                            int64_t order, int64_t D) {
  TORCH_CHECK_VALUE(order == 2 || order == 3, op, ": order must be 2 (quadratic) or 3 (cubic B-spline), got ", order);
  TORCH_CHECK_VALUE(dx > 0 && std::isfinite(dx), op, ": dx must be a positive finite number, got ", dx);
  TORCH_CHECK_VALUE(static_cast<int64_t>(origin.size()) == D, op, ": origin must have ", D, " entries, got ",
                    origin.size());
  for (double o : origin) TORCH_CHECK_VALUE(std::isfinite(o), op, ": origin must be finite, got ", origin);
  if (res.empty()) return;
  TORCH_CHECK_VALUE(static_cast<int64_t>(res.size()) == D, op, ": res must have ", D, " entries, got ", res.size());
  for (int64_t r : res)
    TORCH_CHECK_VALUE(r >= order + 1, op, ": every res entry must be at least ", order + 1,
                      " (the stencil width), got ", res);
  // A checked product: res = [4, 2**62] must not wrap around to a small grid.
  int64_t nodes = 1;
  for (int64_t r : res)
    TORCH_CHECK_VALUE(!__builtin_mul_overflow(nodes, r, &nodes) && nodes <= kMaxGridNodes, op, ": res ", res,
                      " has more than 2**30 nodes, the largest grid the ops accept");
}

inline void check_dt(const char* op, double dt) {
  TORCH_CHECK_VALUE(dt >= 0 && std::isfinite(dt), op, ": dt must be a finite number >= 0, got ", dt);
}

// Allocations sized by the arguments fail naming the op, not with the allocator's text.
template <typename Fn>
auto allocate(const char* op, Fn&& fn) -> decltype(fn()) {
  try {
    return fn();
  } catch (const std::bad_alloc&) {
    TORCH_CHECK_VALUE(false, op, ": not enough memory for the grids of this call");
  } catch (const c10::OutOfMemoryError&) {
    TORCH_CHECK_VALUE(false, op, ": not enough memory for the grids of this call");
  }
}

// Calls fn(std::integral_constant<int, Order>{}) for the supported spline orders.
template <typename Fn>
void dispatch_order(const char* op, int64_t order, Fn&& fn) {
  if (order == 2) {
    fn(std::integral_constant<int, 2>{});
  } else if (order == 3) {
    fn(std::integral_constant<int, 3>{});
  } else {
    TORCH_CHECK_VALUE(false, op, ": order must be 2 (quadratic) or 3 (cubic B-spline), got ", order);
  }
}

inline void check_particles(const char* op, const char* name, const at::Tensor& t, int64_t n, at::IntArrayRef tail,
                            const at::Tensor& like) {
  std::vector<int64_t> shape{n};
  shape.insert(shape.end(), tail.begin(), tail.end());
  TORCH_CHECK_VALUE(t.sizes() == at::IntArrayRef(shape), op, ": ", name, " must have shape ", at::IntArrayRef(shape),
                    ", got ", t.sizes());
  TORCH_CHECK_TYPE(t.scalar_type() == like.scalar_type(), op, ": ", name, " must have dtype ", like.scalar_type(),
                   ", got ", t.scalar_type());
  TORCH_CHECK_VALUE(t.device() == like.device(), op, ": ", name, " must be on ", like.device(), ", got ", t.device());
  TORCH_CHECK_VALUE(t.is_contiguous(), op, ": ", name, " must be contiguous (call .contiguous())");
}

// x [N, D] with D a built dimension (2 or 3); returns D. Every other per-particle shape follows from it.
inline int64_t check_positions(const char* op, const at::Tensor& x) {
  TORCH_CHECK_VALUE(x.dim() == 2 && (x.size(1) == 2 || x.size(1) == 3), op,
                    ": x must have shape [N, 2] or [N, 3], got ", x.sizes());
  TORCH_CHECK_TYPE(x.scalar_type() == at::kFloat || x.scalar_type() == at::kDouble, op,
                   ": x must be float32 or float64, got ", x.scalar_type());
  TORCH_CHECK_VALUE(x.is_contiguous(), op, ": x must be contiguous (call .contiguous())");
  return x.size(1);
}

inline void check_grid(const char* op, const char* name, const at::Tensor& t, c10::ArrayRef<int64_t> res,
                       int64_t channels, const at::Tensor& like) {
  std::vector<int64_t> shape(res.begin(), res.end());
  if (channels > 0) shape.push_back(channels);
  TORCH_CHECK_VALUE(t.sizes() == at::IntArrayRef(shape), op, ": ", name, " must have shape ", at::IntArrayRef(shape),
                    ", got ", t.sizes());
  TORCH_CHECK_TYPE(t.scalar_type() == like.scalar_type(), op, ": ", name, " must have dtype ", like.scalar_type());
  TORCH_CHECK_VALUE(t.device() == like.device(), op, ": ", name, " must be on ", like.device());
  TORCH_CHECK_VALUE(t.is_contiguous(), op, ": ", name, " must be contiguous (call .contiguous())");
}

inline std::vector<int64_t> grid_shape(c10::ArrayRef<int64_t> res, int64_t channels) {
  std::vector<int64_t> shape(res.begin(), res.end());
  if (channels > 0) shape.push_back(channels);
  return shape;
}

inline void check_transfer_inputs(const char* op, const at::Tensor& x, const at::Tensor& v, const at::Tensor& C,
                                  const at::Tensor& tau, const at::Tensor& m, const at::Tensor& vol, int64_t D) {
  const int64_t n = x.size(0);
  check_particles(op, "v", v, n, {D}, x);
  check_particles(op, "C", C, n, {D, D}, x);
  check_particles(op, "stress", tau, n, {D, D}, x);
  check_particles(op, "mass", m, n, {}, x);
  check_particles(op, "vol", vol, n, {}, x);
}

inline void check_material_inputs(const char* op, const at::Tensor& F, const at::Tensor& mu, const at::Tensor& lam,
                           const at::Tensor& material) {
  TORCH_CHECK_VALUE(F.dim() == 3 && (F.size(1) == 2 || F.size(1) == 3) && F.size(2) == F.size(1), op,
                    ": F must have shape [N, 2, 2] or [N, 3, 3], got ", F.sizes());
  TORCH_CHECK_TYPE(F.scalar_type() == at::kFloat || F.scalar_type() == at::kDouble, op,
                   ": F must be float32 or float64, got ", F.scalar_type());
  TORCH_CHECK_VALUE(F.is_contiguous(), op, ": F must be contiguous (call .contiguous())");
  const int64_t n = F.size(0);
  check_particles(op, "mu", mu, n, {}, F);
  check_particles(op, "lam", lam, n, {}, F);
  TORCH_CHECK_VALUE(material.dim() == 1 && material.size(0) == n, op, ": material must have shape [", n, "], got ",
                    material.sizes());
  TORCH_CHECK_TYPE(material.scalar_type() == at::kInt, op, ": material must be int32, got ", material.scalar_type());
  TORCH_CHECK_VALUE(material.device() == F.device() && material.is_contiguous(), op,
                    ": material must be a contiguous tensor on ", F.device());
}

// The status of the failed op call on this thread (defined in csrc/ops.cpp), read by the ops layer through
// torch.ops.mpmtorch.last_status() to raise a typed exception. Every op clears it on entry. It is the one symbol the
// CPU kernel libraries (mpmtorch/_cpu_<level>.so, built per instruction set and loaded after _C) take from _C, so it
// keeps default visibility under -fvisibility=hidden.
__attribute__((visibility("default"))) Status& thread_status();

inline const char* status_argument_name(StatusArg a) {
  switch (a) {
    case StatusArg::kX: return "x";
    case StatusArg::kF: return "F";
    case StatusArg::kMaterial: return "material";
    case StatusArg::kVNew: return "v_new";
    case StatusArg::kCNew: return "C_new";
    case StatusArg::kFNew: return "F_new";
    default: return "?";
  }
}

// Raises a failed kernel status as a ValueError naming the op, the argument and the index, after storing it in
// thread_status(). `t` is the tensor the status names (x, F or material), read on the error path only to print the
// failing entry.
[[noreturn]] inline void raise_status(const char* op, const Status& st, const at::Tensor& t) {
  thread_status() = st;
  const char* arg = status_argument_name(st.argument);
  std::string entry;
  if (st.index >= 0 && st.index < t.size(0)) {
    const at::Tensor row = t.select(0, st.index).to(at::kCPU, at::kDouble).contiguous().reshape({-1});
    for (int64_t k = 0; k < row.numel(); ++k) entry += (k ? ", " : "") + std::to_string(row.data_ptr<double>()[k]);
  }
  switch (st.kind) {
    case StatusKind::kOutOfGrid:
      TORCH_CHECK_VALUE(false, op, ": particle ", st.index, " at ", arg, " = (", entry,
                        ") has a B-spline stencil outside the grid (status out_of_grid, argument ", arg, ")");
    case StatusKind::kNonFiniteInput:
      TORCH_CHECK_VALUE(false, op, ": particle ", st.index, " has a non-finite position ", arg, " = (", entry,
                        ") (status non_finite_input, argument ", arg, ")");
    case StatusKind::kNonFiniteOutput:
      TORCH_CHECK_VALUE(false, op, ": the step produced a non-finite ", arg, " at particle ", st.index,
                        " (status non_finite_output, argument ", arg, ")");
    case StatusKind::kUndefinedStress: {
      double J = 0.0;
      if (t.dim() == 3 && t.size(1) == 2 && t.size(2) == 2 && st.index >= 0 && st.index < t.size(0)) {
        const at::Tensor F = t.select(0, st.index).to(at::kCPU, at::kDouble).contiguous();
        const double* f = F.data_ptr<double>();
        J = f[0] * f[3] - f[1] * f[2];
      }
      TORCH_CHECK_VALUE(false, op, ": neo-Hookean stress is undefined for J = det F <= 0, and particle ", st.index,
                        " has J = ", J, ", F = (", entry, ") (status undefined_stress, argument ", arg, ")");
    }
    case StatusKind::kInvalidMaterial:
      TORCH_CHECK_VALUE(false, op, ": particle ", st.index, " has material id ", entry,
                        ", not a built-in material id (status invalid_material, argument ", arg, ")");
    default:
      TORCH_CHECK(false, op, ": unknown kernel status ", static_cast<int64_t>(st.kind));
  }
  __builtin_unreachable();
}

inline void raise_if_failed(const char* op, const Status& st, const at::Tensor& t) {
  if (!st.ok()) raise_status(op, st, t);
}

// The status of particle p whose stencil left the grid: a non-finite position is its own kind.
template <typename T, int D>
Status outside_status(const T* x, int64_t p) {
  for (int a = 0; a < D; ++a)
    if (!std::isfinite(static_cast<double>(x[p * D + a])))
      return Status::at(StatusKind::kNonFiniteInput, StatusArg::kX, p);
  return Status::at(StatusKind::kOutOfGrid, StatusArg::kX, p);
}

}  // namespace mpmtorch

namespace mpmtorch {

// Calls fn(std::integral_constant<int, D>{}) for the built dimensions of the D-generic ops (transfers and the
// substep, which take stress as an input). The material op is 2D only and does not come through here.
template <typename Fn>
void dispatch_dim(const char* op, int64_t dim, Fn&& fn) {
  if (dim == 2) {
    fn(std::integral_constant<int, 2>{});
  } else if (dim == 3) {
    fn(std::integral_constant<int, 3>{});
  } else {
    TORCH_CHECK_VALUE(false, op, ": x must have shape [N, 2] or [N, 3], got dimension ", dim);
  }
}

// The compile-time choices of a kernel: scalar type, dimension and spline order.
template <typename T, int D, int Order>
struct KernelTypes {
  using scalar_t = T;
  static constexpr int kD = D;
  static constexpr int kO = Order;
};

// Calls fn(KernelTypes<scalar_t, D, Order>{}) for the runtime dimension, spline order and dtype (float32/float64):
// the one place the three dispatches nest, for every op of every backend.
template <typename Fn>
void dispatch_kernel(const char* op, int64_t dim, int64_t order, at::ScalarType dtype, Fn&& fn) {
  dispatch_dim(op, dim, [&](auto d) {
    dispatch_order(op, order, [&](auto o) {
      AT_DISPATCH_FLOATING_TYPES(dtype, "mpmtorch_kernel", [&] {
        fn(KernelTypes<scalar_t, decltype(d)::value, decltype(o)::value>{});
      });
    });
  });
}

}  // namespace mpmtorch
