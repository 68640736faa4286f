// CPU kernels of the fused substep op (P2G -> grid update -> G2P -> advection and F update) and its backward op.
// The backward recomputes the grid from the saved particle state instead of storing it (DESIGN.md, memory model).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <vector>

#include "../glue/substep_ops.h"
#include "../kernel_args.h"
#include "mpmtorch/advect.h"
#include "mpmtorch/grid_update.h"
#include "mpmtorch/transfer.h"
#include "stencils_cpu.h"
#include "strip_schedule.h"

namespace mpmtorch {
namespace {

constexpr int64_t kParticleGrain = 256;
constexpr int64_t kNodeGrain = 1024;
// Scratch grids up to this size are kept per thread between calls (no allocation or page faults per step); larger
// ones are allocated per call and freed, so a large 3D grid is not held after the simulation.
constexpr size_t kKeptScratchBytes = size_t(32) << 20;

// Per-call scratch memory for the grids, reused between calls on the same thread. Its contents are unspecified: the
// kernels zero and write only the rows the particles' stencils touch (RowRange), which are the only ones they read.
template <typename T>
class GridScratch {
 public:
  explicit GridScratch(size_t count) {
    std::vector<T>& kept = kept_buffer();
    if (count * sizeof(T) <= kKeptScratchBytes) {
      if (kept.size() < count) kept.resize(count);
      data_ = kept.data();
    } else {
      own_.resize(count);
      data_ = own_.data();
    }
  }
  T* data() const { return data_; }

 private:
  static std::vector<T>& kept_buffer() {
    thread_local std::vector<T> buffer;
    return buffer;
  }
  std::vector<T> own_;
  T* data_ = nullptr;
};

// Nodes [begin, end) of the rows in `rows`, for a grid whose node count per row (axis 0) is `row_nodes`.
struct NodeRange {
  int64_t begin, end;
  NodeRange(const RowRange& rows, int64_t row_nodes) : begin(rows.lo * row_nodes), end(rows.hi * row_nodes) {}
};

template <typename T>
void zero_nodes(T* a, const NodeRange& r, int64_t per_node) {
  at::parallel_for(r.begin, r.end, kNodeGrain, [&](int64_t begin, int64_t end) {
    std::fill(a + begin * per_node, a + end * per_node, T(0));
  });
}

// P2G and grid update into scratch grids; shared by the forward and the backward (which recomputes them). Only the
// nodes in `nodes` (the rows the stencils touch) are zeroed and updated.
template <typename T, int D, int Order>
void build_grid(const ParticleInputs<T, D>& s, const GridSpec<T, D>& g, const GridUpdateParams<T, D>& gp,
                const StripSchedule& schedule, const NodeRange& nodes, T dt, T* grid_mass, T* grid_mom, T* grid_v) {
  zero_nodes(grid_mass, nodes, 1);
  zero_nodes(grid_mom, nodes, D);
  const T dinv = inertia_inv<T, D, Order>(g);
  schedule.for_each([&](int64_t p) {
    Stencil<T, D, Order> st;
    st.build(Vec<T, D>::load(s.x + p * D), g);
    const Mat<T, D> A = affine_momentum(s.m[p], s.vol[p], Mat<T, D>::load(s.C + p * D * D),
                                        Mat<T, D>::load(s.tau + p * D * D), dt, dinv);
    p2g_particle(st, g, s.m[p], Vec<T, D>::load(s.v + p * D), A, grid_mass, grid_mom, PlainAdd{});
  });
  at::parallel_for(nodes.begin, nodes.end, kNodeGrain, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i)
      grid_update_node(gp, i, grid_mass[i], Vec<T, D>::load(grid_mom + i * D)).store(grid_v + i * D);
  });
}

// The CPU kernels of the substep ops, as the backend policy of SubstepOps (csrc/glue/substep_ops.h).
struct CpuSubstep : CpuBackend {
template <typename T, int D, int Order>
static Status substep(const at::Tensor&, const ParticleInputs<T, D>& s, const T* F, const GridSpec<T, D>& g,
                      const GridUpdateParams<T, D>& gp, T dt, bool clamp, const SubstepOutputs<T, D>& out) {
  T *x_new = out.x, *v_new = out.v, *C_new = out.C, *F_new = out.F;
  Status st;
  RowRange touched;
  const auto rows = stencil_base_rows<T, D, Order>(s.x, s.n, g, st, &touched);
  if (!st.ok()) return st;
  const StripSchedule schedule(rows.data(), s.n, g.res[0], std::integral_constant<int, BSpline<Order>::kWidth>{});
  const int64_t nodes = g.num_nodes();
  const NodeRange active(touched, nodes / g.res[0]);
  const GridScratch<T> scratch(size_t(nodes) * (1 + 2 * D));
  T* const grid_mass = scratch.data();
  T* const grid_mom = grid_mass + nodes;
  T* const grid_v = grid_mom + nodes * D;
  build_grid<T, D, Order>(s, g, gp, schedule, active, dt, grid_mass, grid_mom, grid_v);

  const T dinv = inertia_inv<T, D, Order>(g);
  const ClampBox<T, D, Order> box(g);
  std::atomic<int64_t> first_bad{s.n};
  at::parallel_for(0, s.n, kParticleGrain, [&](int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p) {
      Stencil<T, D, Order> st;
      st.build(Vec<T, D>::load(s.x + p * D), g);
      Vec<T, D> vp;
      Mat<T, D> Cp;
      g2p_particle(st, g, dinv, grid_v, vp, Cp);
      bool inside[D];
      const Vec<T, D> xp = advect_position(Vec<T, D>::load(s.x + p * D), vp, dt, clamp, box, inside);
      const Mat<T, D> Fp = update_deformation(Mat<T, D>::load(F + p * D * D), Cp, dt);
      if (!(all_finite(vp) && all_finite(Cp) && all_finite(Fp))) record_first(first_bad, p);
      xp.store(x_new + p * D);
      vp.store(v_new + p * D);
      Cp.store(C_new + p * D * D);
      Fp.store(F_new + p * D * D);
    }
  });
  const int64_t bad = first_bad.load();
  return bad < s.n ? Status::at(StatusKind::kNonFiniteOutput, StatusArg::kNone, bad) : Status{};
}

template <typename T, int D, int Order>
static Status substep_backward(const at::Tensor&, const ParticleInputs<T, D>& s, const T* F, const GridSpec<T, D>& g,
                               const GridUpdateParams<T, D>& gp, T dt, bool clamp, const SubstepGradsIn<T, D>& gin,
                               const T* v_new, const T* C_new, const P2GGrads<T, D>& out, T* gF) {
  const T *gxn = gin.x, *gvn = gin.v, *gCn = gin.C, *gFn = gin.F;
  T *gx = out.x, *gv = out.v, *gC = out.C, *gtau = out.tau, *gm = out.m, *gvol = out.vol;
  Status st;
  RowRange touched;
  const auto rows = stencil_base_rows<T, D, Order>(s.x, s.n, g, st, &touched);
  if (!st.ok()) return st;
  const StripSchedule schedule(rows.data(), s.n, g.res[0], std::integral_constant<int, BSpline<Order>::kWidth>{});
  const int64_t nodes = g.num_nodes();
  const NodeRange active(touched, nodes / g.res[0]);
  const GridScratch<T> scratch(size_t(nodes) * (2 + 4 * D));
  T* const grid_mass = scratch.data();
  T* const grid_mom = grid_mass + nodes;
  T* const grid_v = grid_mom + nodes * D;
  build_grid<T, D, Order>(s, g, gp, schedule, active, dt, grid_mass, grid_mom, grid_v);

  const T dinv = inertia_inv<T, D, Order>(g);
  const ClampBox<T, D, Order> box(g);
  // One pass in strip order (so the scatter of dL/dv_i stays race-free and deterministic): the particle's total
  // dL/dv' and dL/dC' (through x' and F' too; v' and C' are the forward's outputs, not recomputed), dL/dF, and the
  // G2P VJP, which scatters to the grid and gathers this particle's dL/dx in the same stencil loop.
  T* const grad_grid_v = grid_v + nodes * D;
  zero_nodes(grad_grid_v, active, D);
  schedule.for_each([&](int64_t p) {
    Stencil<T, D, Order> st;
    const Vec<T, D> xp = Vec<T, D>::load(s.x + p * D);
    st.build(xp, g);
    const Vec<T, D> vp = Vec<T, D>::load(v_new + p * D);
    const Mat<T, D> Cp = Mat<T, D>::load(C_new + p * D * D);
    bool inside[D];
    advect_position(xp, vp, dt, clamp, box, inside);
    Vec<T, D> gx_dir, gvp;
    for (int a = 0; a < D; ++a) {
      gx_dir[a] = inside[a] ? gxn[p * D + a] : T(0);
      gvp[a] = gvn[p * D + a] + dt * gx_dir[a];
    }
    Mat<T, D> gCp = Mat<T, D>::load(gCn + p * D * D);
    Mat<T, D> grad_F;
    update_deformation_vjp(Mat<T, D>::load(F + p * D * D), Cp, dt, Mat<T, D>::load(gFn + p * D * D), gCp, grad_F);
    grad_F.store(gF + p * D * D);
    Vec<T, D> gx_g2p;
    g2p_particle_vjp(st, g, dinv, grid_v, gvp, gCp, grad_grid_v, gx_g2p, true, true, PlainAdd{});
    for (int a = 0; a < D; ++a) gx[p * D + a] = gx_dir[a] + gx_g2p[a];
  });
  T* const grad_grid_mass = grad_grid_v + nodes * D;
  T* const grad_grid_mom = grad_grid_mass + nodes;
  at::parallel_for(active.begin, active.end, kNodeGrain, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      Vec<T, D> gmom;
      grid_update_node_vjp(gp, i, grid_mass[i], Vec<T, D>::load(grid_mom + i * D),
                           Vec<T, D>::load(grad_grid_v + i * D), grad_grid_mass[i], gmom);
      gmom.store(grad_grid_mom + i * D);
    }
  });
  at::parallel_for(0, s.n, kParticleGrain, [&](int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p) {
      Stencil<T, D, Order> st;
      st.build(Vec<T, D>::load(s.x + p * D), g);
      const Mat<T, D> Cp = Mat<T, D>::load(s.C + p * D * D);
      const Mat<T, D> taup = Mat<T, D>::load(s.tau + p * D * D);
      const Mat<T, D> A = affine_momentum(s.m[p], s.vol[p], Cp, taup, dt, dinv);
      Vec<T, D> grad_x, grad_v;
      Mat<T, D> grad_A;
      T grad_m;
      p2g_particle_vjp(st, g, s.m[p], Vec<T, D>::load(s.v + p * D), A, grad_grid_mass, grad_grid_mom,
                       grad_x, grad_v, grad_A, grad_m);
      const T s_tau = -dt * s.vol[p] * dinv;
      for (int a = 0; a < D; ++a) {
        gx[p * D + a] += grad_x[a];
        gv[p * D + a] = grad_v[a];
        for (int b = 0; b < D; ++b) {
          gC[(p * D + a) * D + b] = s.m[p] * grad_A.m[a][b];
          gtau[(p * D + a) * D + b] = s_tau * grad_A.m[a][b];
        }
      }
      gm[p] = grad_m + frobenius_dot(grad_A, Cp);
      gvol[p] = -dt * dinv * frobenius_dot(grad_A, taup);
    }
  });
  return st;
}

};

}  // namespace

TORCH_LIBRARY_IMPL(mpmtorch, CPU, m) { SubstepOps<CpuSubstep>::register_impls(m); }

}  // namespace mpmtorch
