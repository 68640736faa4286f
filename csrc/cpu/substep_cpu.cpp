// CPU kernels of the fused substep ops (P2G -> grid update -> G2P -> advection and F update) and their backward ops.
// The backward recomputes the grid from the saved particle state instead of storing it (DESIGN.md, memory model).
// substep reads each particle's Kirchhoff stress from a tensor; substep_elastic evaluates the built-in material of F
// in the kernel (into a scratch buffer before P2G, its VJP inside the P2G VJP), so a step is one op and one autograd
// node and saves no stress.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <vector>

#include "../glue/substep_ops.h"
#include "../kernel_args.h"
#include "stress_lanes.h"
#include "transfer_lanes.h"
#include "mpmtorch/advect.h"
#include "mpmtorch/grid_update.h"
#include "mpmtorch/material.h"
#include "mpmtorch/transfer.h"
#include "stencils_cpu.h"
#include "strip_schedule.h"

namespace mpmtorch {
namespace {

constexpr int64_t kParticleGrain = 256;
constexpr int64_t kNodeGrain = 1024;
// Zeroing is split between threads in chunks of at least this many values. Each thread zeroes about the nodes it
// then scatters to (the box's lines and the scatter's runs of bins both go in grid order), and the other core, which
// wrote half of those lines in the last step, does not have to give them up to one thread zeroing them all.
// Two-thread 128² forward (a traced build): two memsets on the calling thread, 1.0-3.8 us a step while the other
// thread waited; one region of both threads, 1.5-1.7 us.
constexpr int64_t kZeroGrainValues = int64_t(1) << 12;
// Scratch grids up to this size are kept per thread between calls (no allocation or page faults per step); larger
// ones are allocated per call and freed, so a large 3D grid is not held after the simulation.
constexpr size_t kKeptScratchBytes = size_t(32) << 20;

// Per-call scratch memory (the grids, the stencils), reused between calls on the same thread. Its contents are
// unspecified: the kernels zero and write only the box of grid nodes the particles' stencils touch (NodeBox), the
// only nodes they read, and write each particle's stencil before reading it.
template <typename T>
class Scratch {
 public:
  explicit Scratch(size_t count) {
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

// Zeroes the nodes of `box` in a grid of scalars (`scalars`, may be null) and one of D-vectors (`vectors`), in one
// parallel region.
template <typename T, int D>
void zero_nodes(T* scalars, T* vectors, const NodeBox<D>& box) {
  for_each_node_span(box, std::max<int64_t>(1, kZeroGrainValues / (1 + D)), [&](int64_t begin, int64_t end) {
    if (scalars != nullptr) std::fill(scalars + begin, scalars + end, T(0));
    std::fill(vectors + begin * D, vectors + end * D, T(0));
  });
}

// Where a substep's Kirchhoff stress comes from: the stress tensor (substep: ParticleInputs::tau), or the built-in
// material of F evaluated here (substep_elastic: `elastic`). `keep`, where given, receives each particle's stress (the
// lane passes' P2G gathers it from there; the backward reuses it in the P2G VJP instead of evaluating a 3D polar
// decomposition twice).
template <typename T, int D>
struct StressSource {
  const T* tau = nullptr;
  const ElasticInputs<T>* elastic = nullptr;
  const T* F = nullptr;
  T* keep = nullptr;
  std::atomic<int64_t>* first_undefined = nullptr;  // the first particle whose built-in stress is undefined
#if defined(MPMTORCH_CPU_LANES)
  // Where given (the 3D backward), the fixed-corotated blocks also keep their polar decomposition for the P2G VJP.
  const KeptRotations<T>* rotations = nullptr;
#endif

  // Always inlined (MPM_HOST_DEVICE): called out of line, the P2G loop spilled and reloaded its stencil around it.
  MPM_HOST_DEVICE Mat<T, D> at(int64_t p) const {
    if (elastic == nullptr) return Mat<T, D>::load(tau + p * D * D);
    Mat<T, D> t = Mat<T, D>::zero();
    const int32_t id = elastic->material[p];
    const bool ok = id >= 0 && id < kNumMaterials &&
                    kirchhoff_stress<T>(id, Mat<T, D>::load(F + p * D * D), elastic->mu[p], elastic->lam[p], t);
    if (!ok) record_first(*first_undefined, p);
    if (keep != nullptr) t.store(keep + p * D * D);
    return t;
  }
#if defined(MPMTORCH_CPU_LANES)
  // The lane passes' P2G gathers the stress as it gathers a stress tensor: tau itself, or every particle's built-in
  // stress evaluated into `keep` first, in blocks of N consecutive particles (fixed by the index, so the bits do not
  // depend on the thread count): a block all of fixed-corotated material in lanes, any other block per particle.
  // evaluate_blocks(begin, end) evaluates the blocks whose first particle lies in [begin, end): called for the
  // chunks of stencil_bins' region, which covers [0, n), it evaluates every block once without a region of its own
  // (one more region measured slower two-thread 64² forwards). Evaluated inside P2G's blocks instead (through
  // session 11), the stress ran on the schedule's blocks, stored `keep` one value at a time and lengthened the P2G
  // loop; evaluating it first measured 2-11% faster float64 steps at 128² (the two alternated in one process),
  // float32 0-3%.
  void evaluate_blocks(int64_t begin, int64_t end, int64_t n) const {
    constexpr int64_t N = Lanes<T>::N;
    for (int64_t p0 = (begin + N - 1) / N * N; p0 < end; p0 += N) {
      const int count = int(std::min<int64_t>(N, n - p0));
      if (fixed_corotated_stress_if_uniform<T, D>(elastic->material, F, elastic->mu, elastic->lam, p0, count, keep,
                                                  rotations))
        continue;
      for (int64_t p = p0; p < p0 + count; ++p) at(p);  // at() stores to keep
    }
  }
  // What the lane passes' P2G gathers: tau, or `keep` once evaluate_blocks has covered [0, n).
  const T* lanes_tau() const { return elastic != nullptr ? keep : tau; }
#endif
  // The status of an undefined built-in stress, as the stress op reports it (csrc/cpu/material_cpu.cpp).
  Status status(int64_t n) const {
    if (elastic == nullptr) return {};
    const int64_t p = first_undefined->load();
    if (p >= n) return {};
    const bool valid_id = elastic->material[p] >= 0 && elastic->material[p] < kNumMaterials;
    return valid_id ? Status::at(StatusKind::kUndefinedStress, StatusArg::kF, p)
                    : Status::at(StatusKind::kInvalidMaterial, StatusArg::kMaterial, p);
  }
};

// stencil_bins' per-chunk work for a substep: the built-in stress of the chunk's blocks where `evaluate` (the lane
// passes with a built-in material), nothing otherwise.
template <typename T, int D>
auto stress_chunks(const StressSource<T, D>& stress, int64_t n, bool evaluate) {
  return [&stress, n, evaluate](int64_t begin, int64_t end) {
#if defined(MPMTORCH_CPU_LANES)
    if (evaluate) stress.evaluate_blocks(begin, end, n);
#else
    (void)stress, (void)n, (void)evaluate, (void)begin, (void)end;
#endif
  };
}

// P2G and grid update into scratch grids; shared by the forward and the backward (which recomputes them). Only the
// nodes in `nodes` (the box the stencils touch) are zeroed and updated. `keep_stencils`, where given, receives each
// particle's stencil, for later passes over the same positions to read instead of building it again.
template <typename T, int D, int Order>
void build_grid(const ParticleInputs<T, D>& s, const StressSource<T, D>& stress, const GridSpec<T, D>& g,
                const GridUpdateParams<T, D>& gp, const StripSchedule& schedule, const NodeBox<D>& nodes, T dt,
                T* grid_mass, T* grid_mom, T* grid_v, Stencil<T, D, Order>* keep_stencils) {
  zero_nodes<T, D>(grid_mass, grid_mom, nodes);
  const T dinv = inertia_inv<T, D, Order>(g);
#if defined(MPMTORCH_CPU_LANES)
  // The lanes keep no stencils (the lane passes after this build theirs again): a caller that wants them gets the
  // scalar loop.
  if (lanes_fit<T, D>(s.n, g.num_nodes()) && keep_stencils == nullptr) {
    const P2GLaneArgs<T, D> lanes{s.x, s.v, s.C, s.m, s.vol};
    const T* const tau = stress.lanes_tau();  // the caller evaluated a built-in stress (StressSource)
    const auto stress_of = [tau](const LaneIndex<T>& particle, const int64_t*, int) {
      return gather_mat<D>(tau, particle);
    };
    schedule.for_each_block<Lanes<T>::N>([&](const int64_t* ps, int count) {
      p2g_block<T, D, Order>(ps, count, lanes, stress_of, g, dt, dinv, grid_mass, grid_mom);
    });
  } else  // NOLINT(readability/braces): the scalar loop below is the other branch
#endif
  {
    schedule.for_each([&](int64_t p) {
      Stencil<T, D, Order> st;  // a local: the grid stores below cannot alias it
      st.build(Vec<T, D>::load(s.x + p * D), g);
      if (keep_stencils != nullptr) keep_stencils[p] = st;
      const Mat<T, D> A =
          affine_momentum(s.m[p], s.vol[p], Mat<T, D>::load(s.C + p * D * D), stress.at(p), dt, dinv);
      p2g_particle(st, g, s.m[p], Vec<T, D>::load(s.v + p * D), A, grid_mass, grid_mom, PlainAdd{});
    });
  }
  for_each_node_span(nodes, kNodeGrain, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i)
      grid_update_node(gp, i, grid_mass[i], Vec<T, D>::load(grid_mom + i * D)).store(grid_v + i * D);
  });
}

// The forward of both substep ops; `elastic` null: the stress is s.tau.
template <typename T, int D, int Order>
Status substep_forward(const ParticleInputs<T, D>& s, const T* F, const ElasticInputs<T>* elastic,
                       const GridSpec<T, D>& g, const GridUpdateParams<T, D>& gp, T dt, bool clamp,
                       const SubstepOutputs<T, D>& out) {
  T *x_new = out.x, *v_new = out.v, *C_new = out.C, *F_new = out.F;
  const trace::Span span(trace::kForward, "substep_forward");
  Status st;
  const int64_t nodes = g.num_nodes();
#if defined(MPMTORCH_CPU_LANES)
  const bool lanes = lanes_fit<T, D>(s.n, nodes);
#else
  const bool lanes = false;
#endif
  // The lane passes evaluate the built-in stress into a buffer before P2G (StressSource::evaluate_blocks).
  const bool stress_buffer = elastic != nullptr && lanes;
  const Scratch<T> scratch(size_t(nodes) * (1 + 2 * D) + (stress_buffer ? size_t(s.n) * D * D : 0));
  T* const grid_mass = scratch.data();
  T* const grid_mom = grid_mass + nodes;
  T* const grid_v = grid_mom + nodes * D;
  std::atomic<int64_t> first_undefined{s.n};
  const StressSource<T, D> stress{s.tau, elastic, F, stress_buffer ? grid_v + nodes * D : nullptr, &first_undefined};
  NodeBox<D> active;
  const auto bins = stencil_bins<T, D, Order>(s.x, s.n, g, st, &active, stress_chunks(stress, s.n, stress_buffer));
  if (!st.ok()) return st;
  const StripSchedule schedule(bins.data(), s.n, grid_strips<T, D, Order>(g));
  // The G2P pass below builds each stencil again: keeping them from P2G measured more instructions in the forward
  // (storing and reloading a stencil costs more than building it once more); the backward's two later passes gain.
  build_grid<T, D, Order>(s, stress, g, gp, schedule, active, dt, grid_mass, grid_mom, grid_v, nullptr);
  st = stress.status(s.n);
  if (!st.ok()) return st;

  const T dinv = inertia_inv<T, D, Order>(g);
  const ClampBox<T, D, Order> box(g);
  std::atomic<int64_t> first_bad{s.n};
#if defined(MPMTORCH_CPU_LANES)
  if (lanes) {
    constexpr int64_t N = Lanes<T>::N;
    const G2PLaneArgs<T, D> args{s.n, s.x, F, grid_v, x_new, v_new, C_new, F_new};
    cpu_parallel_for(0, (s.n + N - 1) / N, kParticleGrain / N, [&](int64_t begin, int64_t end) {
      for (int64_t b = begin; b < end; ++b) g2p_advect_block<T, D, Order>(b, args, g, dinv, dt, clamp, box, first_bad);
    });
  } else  // NOLINT(readability/braces): the scalar loop below is the other branch
#endif
  {
    cpu_parallel_for(0, s.n, kParticleGrain, [&](int64_t begin, int64_t end) {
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
  }
  const int64_t bad = first_bad.load();
  return bad < s.n ? Status::at(StatusKind::kNonFiniteOutput, StatusArg::kNone, bad) : Status{};
}

// The backward of both substep ops. `elastic` null: dL/dtau goes to out.tau; otherwise it is pulled back through the
// built-in stress into gF and `elastic_grads` (out.tau unused).
template <typename T, int D, int Order>
Status substep_backward_impl(const ParticleInputs<T, D>& s, const T* F, const ElasticInputs<T>* elastic,
                             const GridSpec<T, D>& g, const GridUpdateParams<T, D>& gp, T dt, bool clamp,
                             const SubstepGradsIn<T, D>& gin, const T* v_new, const T* C_new,
                             const P2GGrads<T, D>& out, T* gF, const ElasticGrads<T>& elastic_grads) {
  const T *gxn = gin.x, *gvn = gin.v, *gCn = gin.C, *gFn = gin.F;
  T *gx = out.x, *gv = out.v, *gC = out.C, *gtau = out.tau, *gm = out.m, *gvol = out.vol;
  const trace::Span span(trace::kBackward, "substep_backward");
  Status st;
  const int64_t nodes = g.num_nodes();
#if defined(MPMTORCH_CPU_LANES)
  const bool lanes = lanes_fit<T, D>(s.n, nodes);
  // 3D: the recomputed stress keeps its blocks' polar decompositions, so the stress VJP in the P2G VJP below does not
  // decompose F a second time (README, Speed: "The 3D rotation kept for its VJP").
  const bool keep_rotations = D == 3 && elastic != nullptr && lanes;
  const size_t kept_rotations = keep_rotations ? size_t(KeptRotations<T>::size(s.n)) : 0;
#else
  const bool lanes = false;
  const size_t kept_rotations = 0;
#endif
  const size_t kept_stress = elastic != nullptr ? size_t(s.n) * D * D : 0;
  const Scratch<T> scratch(size_t(nodes) * (2 + 4 * D) + kept_stress + kept_rotations);
  T* const grid_mass = scratch.data();
  T* const grid_mom = grid_mass + nodes;
  T* const grid_v = grid_mom + nodes * D;
  T* const stress_kept = elastic != nullptr ? grid_mass + size_t(nodes) * (2 + 4 * D) : nullptr;
  std::atomic<int64_t> first_undefined{s.n};
#if defined(MPMTORCH_CPU_LANES)
  const KeptRotations<T> rotations{grid_mass + size_t(nodes) * (2 + 4 * D) + kept_stress,
                                   KeptRotations<T>::padded(s.n)};
  const StressSource<T, D> stress{s.tau, elastic, F, stress_kept, &first_undefined,
                                  keep_rotations ? &rotations : nullptr};
#else
  const StressSource<T, D> stress{s.tau, elastic, F, stress_kept, &first_undefined};
#endif
  NodeBox<D> active;
  const auto bins = stencil_bins<T, D, Order>(s.x, s.n, g, st, &active,
                                              stress_chunks(stress, s.n, elastic != nullptr && lanes));
  if (!st.ok()) return st;
  const StripSchedule schedule(bins.data(), s.n, grid_strips<T, D, Order>(g));
  // The scalar passes read the stencils the recomputed P2G keeps (6-8% fewer instructions in a 2D backward); the
  // lane passes build theirs again, which costs less than loading kept ones into lanes.
  const Scratch<Stencil<T, D, Order>> stencils(lanes ? 0 : size_t(s.n));
  build_grid<T, D, Order>(s, stress, g, gp, schedule, active, dt, grid_mass, grid_mom, grid_v,
                          lanes ? nullptr : stencils.data());
  st = stress.status(s.n);
  if (!st.ok()) return st;

  const T dinv = inertia_inv<T, D, Order>(g);
  const ClampBox<T, D, Order> box(g);
  // One pass in strip order (so the scatter of dL/dv_i stays race-free and deterministic): the particle's total
  // dL/dv' and dL/dC' (through x' and F' too; v' and C' are the forward's outputs, not recomputed), dL/dF, and the
  // G2P VJP, which scatters to the grid and gathers this particle's dL/dx in the same stencil loop.
  T* const grad_grid_v = grid_v + nodes * D;
  zero_nodes<T, D>(nullptr, grad_grid_v, active);
#if defined(MPMTORCH_CPU_LANES)
  if (lanes) {
    const G2PVjpLaneArgs<T, D> args{s.x, F, v_new, C_new, gxn, gvn, gCn, gFn, grid_v, grad_grid_v, gx, gF};
    schedule.for_each_block<Lanes<T>::N>([&](const int64_t* ps, int count) {
      g2p_vjp_block<T, D, Order>(ps, count, args, g, dinv, dt, clamp, box);
    });
  } else  // NOLINT(readability/braces): the scalar loop below is the other branch
#endif
  schedule.for_each([&](int64_t p) {
    const Stencil<T, D, Order>& st = stencils.data()[p];
    const Vec<T, D> xp = Vec<T, D>::load(s.x + p * D);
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
  for_each_node_span(active, kNodeGrain, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      Vec<T, D> gmom;
      grid_update_node_vjp(gp, i, grid_mass[i], Vec<T, D>::load(grid_mom + i * D),
                           Vec<T, D>::load(grad_grid_v + i * D), grad_grid_mass[i], gmom);
      gmom.store(grad_grid_mom + i * D);
    }
  });
  // dL/dtau of particle p: to out.tau, or pulled back through the built-in stress into gF and elastic_grads.
  const auto store_grad_tau = [&](int64_t p, const Mat<T, D>& grad_tau) {
    if (elastic == nullptr) {
      grad_tau.store(gtau + p * D * D);
      return;
    }
    // dL/dF gets the stress's pull-back added to the F-update's (stored by the pass above), in the order autograd
    // adds the stress op's and the substep op's dL/dF: the same bits as the two ops at the baseline level (the lanes
    // below evaluate a fixed-corotated block's stress with other FMA contractions: equal to rounding).
    Mat<T, D> grad_F_stress;
    kirchhoff_stress_vjp<T>(elastic->material[p], Mat<T, D>::load(F + p * D * D), elastic->mu[p], elastic->lam[p],
                            grad_tau, grad_F_stress, elastic_grads.mu[p], elastic_grads.lam[p]);
    for (int a = 0; a < D; ++a)
      for (int b = 0; b < D; ++b) gF[(p * D + a) * D + b] += grad_F_stress.m[a][b];
  };
  const T* const tau_used = elastic != nullptr ? stress_kept : s.tau;
#if defined(MPMTORCH_CPU_LANES)
  if (lanes) {
    constexpr int64_t N = Lanes<T>::N;
    const P2GVjpLaneArgs<T, D> args{s.n, s.x, s.v, s.C, s.m, s.vol, tau_used, grad_grid_mass, grad_grid_mom,
                                    gx,  gv,  gC,  gm,  gvol};
    // A block all of fixed-corotated material pulls dL/dtau back through its stress in lanes.
    const auto grad_tau_lanes = [&](const LaneIndex<T>& particle, int64_t p0, int valid,
                                    const Mat<Lanes<T>, D>& grad_tau) {
      using L = Lanes<T>;
      int64_t ps[L::N];
      for (int l = 0; l < valid; ++l) ps[l] = p0 + l;
      if (elastic != nullptr && all_fixed_corotated(elastic->material, ps, valid)) {
        Mat<L, D> grad_F_stress;
        L grad_mu, grad_lam;
        const Mat<L, D> Fp = gather_mat<D>(F, particle);
        const L mup = L::gather(elastic->mu, particle), lamp = L::gather(elastic->lam, particle);
        bool pulled_back = false;
        if constexpr (D == 3) {
          if (keep_rotations) {  // the stress pass kept this block's decomposition (the same blocks: p0 = b N)
            Mat<L, 3> R, K_inv;
            rotations.load(p0, R, K_inv);
            fixed_corotated_stress_3d_vjp(Fp, mup, lamp, grad_tau, R, K_inv, grad_F_stress, grad_mu, grad_lam);
            pulled_back = true;
          }
        }
        if (!pulled_back) fixed_corotated_stress_vjp(Fp, mup, lamp, grad_tau, grad_F_stress, grad_mu, grad_lam);
        for (int l = 0; l < valid; ++l) {
          const int64_t p = p0 + l;
          for (int e = 0; e < D * D; ++e) gF[p * D * D + e] += grad_F_stress.m[e / D][e % D].v[l];
          elastic_grads.mu[p] = grad_mu.v[l];
          elastic_grads.lam[p] = grad_lam.v[l];
        }
        return;
      }
      for (int l = 0; l < valid; ++l) store_grad_tau(p0 + l, lane_of(grad_tau, l));
    };
    cpu_parallel_for(0, (s.n + N - 1) / N, kParticleGrain / N, [&](int64_t begin, int64_t end) {
      for (int64_t b = begin; b < end; ++b) p2g_vjp_block<T, D, Order>(b, args, g, dt, dinv, grad_tau_lanes);
    });
    return st;
  }
#endif
  cpu_parallel_for(0, s.n, kParticleGrain, [&](int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p) {
      const Stencil<T, D, Order>& st = stencils.data()[p];
      const Mat<T, D> Cp = Mat<T, D>::load(s.C + p * D * D);
      const Mat<T, D> taup = Mat<T, D>::load(tau_used + p * D * D);
      const Mat<T, D> A = affine_momentum(s.m[p], s.vol[p], Cp, taup, dt, dinv);
      Vec<T, D> grad_x, grad_v;
      Mat<T, D> grad_A;
      T grad_m;
      p2g_particle_vjp(st, g, s.m[p], Vec<T, D>::load(s.v + p * D), A, grad_grid_mass, grad_grid_mom,
                       grad_x, grad_v, grad_A, grad_m);
      const T s_tau = -dt * s.vol[p] * dinv;
      Mat<T, D> grad_tau;
      for (int a = 0; a < D; ++a) {
        gx[p * D + a] += grad_x[a];
        gv[p * D + a] = grad_v[a];
        for (int b = 0; b < D; ++b) {
          gC[(p * D + a) * D + b] = s.m[p] * grad_A.m[a][b];
          grad_tau.m[a][b] = s_tau * grad_A.m[a][b];
        }
      }
      store_grad_tau(p, grad_tau);
      gm[p] = grad_m + frobenius_dot(grad_A, Cp);
      gvol[p] = -dt * dinv * frobenius_dot(grad_A, taup);
    }
  });
  return st;
}

// The CPU kernels of the substep ops, as the backend policy of SubstepOps (csrc/glue/substep_ops.h).
struct CpuSubstep : CpuBackend {
  static constexpr bool kFusedStress = true;  // substep_elastic runs as one kernel (see SubstepOps)

  template <typename T, int D, int Order>
  static Status substep(const at::Tensor&, const ParticleInputs<T, D>& s, const T* F, const GridSpec<T, D>& g,
                        const GridUpdateParams<T, D>& gp, T dt, bool clamp, const SubstepOutputs<T, D>& out) {
    return substep_forward<T, D, Order>(s, F, nullptr, g, gp, dt, clamp, out);
  }

  template <typename T, int D, int Order>
  static Status substep_elastic(const at::Tensor&, const ParticleInputs<T, D>& s, const T* F,
                                const ElasticInputs<T>& elastic, const GridSpec<T, D>& g,
                                const GridUpdateParams<T, D>& gp, T dt, bool clamp, const SubstepOutputs<T, D>& out) {
    return substep_forward<T, D, Order>(s, F, &elastic, g, gp, dt, clamp, out);
  }

  template <typename T, int D, int Order>
  static Status substep_backward(const at::Tensor&, const ParticleInputs<T, D>& s, const T* F,
                                 const GridSpec<T, D>& g, const GridUpdateParams<T, D>& gp, T dt, bool clamp,
                                 const SubstepGradsIn<T, D>& gin, const T* v_new, const T* C_new,
                                 const P2GGrads<T, D>& out, T* gF) {
    return substep_backward_impl<T, D, Order>(s, F, nullptr, g, gp, dt, clamp, gin, v_new, C_new, out, gF, {});
  }

  template <typename T, int D, int Order>
  static Status substep_elastic_backward(const at::Tensor&, const ParticleInputs<T, D>& s, const T* F,
                                         const ElasticInputs<T>& elastic, const GridSpec<T, D>& g,
                                         const GridUpdateParams<T, D>& gp, T dt, bool clamp,
                                         const SubstepGradsIn<T, D>& gin, const T* v_new, const T* C_new,
                                         const P2GGrads<T, D>& out, T* gF, const ElasticGrads<T>& elastic_grads) {
    return substep_backward_impl<T, D, Order>(s, F, &elastic, g, gp, dt, clamp, gin, v_new, C_new, out, gF,
                                              elastic_grads);
  }
};

}  // namespace

TORCH_LIBRARY_IMPL(mpmtorch, CPU, m) { SubstepOps<CpuSubstep>::register_impls(m); }

}  // namespace mpmtorch
