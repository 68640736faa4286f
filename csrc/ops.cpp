// The one schema block of mpmtorch: every op and its backward op. Backends register their implementations next to
// their kernels (csrc/cpu/*.cpp, csrc/cuda/*.cpp) through the glue written once per op family (csrc/glue/). Autograd and fake (meta) kernels are registered in Python
// (mpmtorch/ops/functions.py). Importing the extension module only loads these registrations; it exports no functions.
// The CPU kernels live in their own libraries, one per instruction-set level (mpmtorch/_cpu_<level>.so), of which
// mpmtorch/ops/extension.py loads one after this module.
#include <Python.h>
#include <torch/library.h>

#include <string>
#include <vector>

#include "op_status.h"

namespace mpmtorch {

// Exported (default visibility, as its declaration in csrc/kernel_args.h says): the CPU kernel libraries take it from
// here, so every op reports through the one per-thread status.
__attribute__((visibility("default"))) Status& thread_status() {
  static thread_local Status status;
  return status;
}

namespace {

// [kind, argument, index] of the last failed op call on this thread (StatusKind / StatusArg numbering of
// csrc/op_status.h; [0, 0, -1] when the last call succeeded). Read by mpmtorch/ops/errors.py on the error path.
std::vector<int64_t> last_status() {
  const Status& s = thread_status();
  return {static_cast<int64_t>(s.kind), static_cast<int64_t>(s.argument), s.index};
}

// The instruction-set levels of the CPU kernel libraries (setup.py builds one per level) that this CPU can run, from
// the lowest: mpmtorch/ops/extension.py loads the highest one that was built. Asked of the compiler's CPU-feature
// probe (cpuid, and the OS's support for the wider registers), not of the flags _C was compiled with.
std::vector<std::string> cpu_levels() {
  std::vector<std::string> levels{"baseline"};
#if defined(__x86_64__)
  __builtin_cpu_init();
#if defined(__GNUC__) && !defined(__clang__) && __GNUC__ >= 12
  // The exact feature sets of -march=x86-64-v3 / -v4, which the libraries are compiled with.
  const bool v3 = __builtin_cpu_supports("x86-64-v3"), v4 = __builtin_cpu_supports("x86-64-v4");
#else
  // Older compilers cannot name the levels: their defining features (every CPU with these has the rest of the level).
  const bool v3 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") && __builtin_cpu_supports("bmi2");
  const bool v4 = v3 && __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
                  __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512vl");
#endif
  if (v3) levels.push_back("avx2");
  if (v3 && v4) levels.push_back("avx512");
#endif
  return levels;
}

}  // namespace
}  // namespace mpmtorch

// `import mpmtorch._C` must find a module-init function (PyMODINIT_FUNC keeps it visible under
// -fvisibility=hidden); the module itself is empty.
PyMODINIT_FUNC PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module_def);
}

TORCH_LIBRARY(mpmtorch, m) {
  // The status behind the last error an op of this library raised on this thread (no tensors: one kernel for all
  // backends).
  m.def("last_status() -> int[]", &mpmtorch::last_status);
  m.def("cpu_levels() -> str[]", &mpmtorch::cpu_levels);
  // Grid arguments: origin (world units, one per axis), dx (node spacing), res (nodes per axis), order (2 quadratic,
  // 3 cubic B-spline).
  m.def(
      "p2g(Tensor x, Tensor v, Tensor C, Tensor stress, Tensor mass, Tensor vol, float[] origin, float dx, "
      "int[] res, int order, float dt) -> (Tensor, Tensor)");
  m.def(
      "p2g_backward(Tensor grad_grid_mass, Tensor grad_grid_momentum, Tensor x, Tensor v, Tensor C, Tensor stress, "
      "Tensor mass, Tensor vol, float[] origin, float dx, int[] res, int order, float dt) "
      "-> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
  m.def("g2p(Tensor grid_v, Tensor x, float[] origin, float dx, int order) -> (Tensor, Tensor)");
  m.def(
      "g2p_backward(Tensor grad_v, Tensor grad_C, Tensor grid_v, Tensor x, float[] origin, float dx, int order) "
      "-> (Tensor, Tensor)");
  m.def("p2g_mass(Tensor x, Tensor mass, float[] origin, float dx, int[] res, int order) -> Tensor");
  m.def(
      "p2g_mass_backward(Tensor grad_grid_mass, Tensor x, Tensor mass, float[] origin, float dx, int[] res, "
      "int order) -> (Tensor, Tensor)");
  m.def("kirchhoff_stress(Tensor F, Tensor mu, Tensor lam, Tensor material) -> Tensor");
  m.def(
      "kirchhoff_stress_backward(Tensor grad_tau, Tensor F, Tensor mu, Tensor lam, Tensor material) "
      "-> (Tensor, Tensor, Tensor)");
  m.def(
      "substep(Tensor x, Tensor v, Tensor C, Tensor F, Tensor stress, Tensor mass, Tensor vol, float[] origin, "
      "float dx, int[] res, int order, float dt, float[] gravity, float drag, float mass_threshold, "
      "int[] wall_kind, int[] wall_band, bool clamp, int tiles=1) -> (Tensor, Tensor, Tensor, Tensor)");
  // tiles: B independent scenes whose grids lie back to back along axis 0 (res[0] = B x nodes per scene); each
  // scene's walls and position clamp act at its own faces, and no stencil may cross a tile face. 1: one scene.
  // substep_backward takes the forward's outputs v_new and C_new (kept anyway as the next step's inputs) instead of
  // recomputing G2P.
  m.def(
      "substep_backward(Tensor grad_x_new, Tensor grad_v_new, Tensor grad_C_new, Tensor grad_F_new, Tensor v_new, "
      "Tensor C_new, Tensor x, Tensor v, Tensor C, Tensor F, Tensor stress, Tensor mass, Tensor vol, float[] origin, float dx, int[] res, "
      "int order, float dt, float[] gravity, float drag, float mass_threshold, int[] wall_kind, int[] wall_band, "
      "bool clamp, int tiles=1) -> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
  // substep with the built-in materials' Kirchhoff stress of F (the kirchhoff_stress op's) in place of a stress
  // tensor: one op per step, and the backward saves no stress. Its backward returns (grad_x, grad_v, grad_C, grad_F,
  // grad_mu, grad_lam, grad_mass, grad_vol).
  m.def(
      "substep_elastic(Tensor x, Tensor v, Tensor C, Tensor F, Tensor mu, Tensor lam, Tensor material, Tensor mass, "
      "Tensor vol, float[] origin, float dx, int[] res, int order, float dt, float[] gravity, float drag, "
      "float mass_threshold, int[] wall_kind, int[] wall_band, bool clamp, int tiles=1) "
      "-> (Tensor, Tensor, Tensor, Tensor)");
  m.def(
      "substep_elastic_backward(Tensor grad_x_new, Tensor grad_v_new, Tensor grad_C_new, Tensor grad_F_new, "
      "Tensor v_new, Tensor C_new, Tensor x, Tensor v, Tensor C, Tensor F, Tensor mu, Tensor lam, Tensor material, "
      "Tensor mass, Tensor vol, float[] origin, float dx, int[] res, int order, float dt, float[] gravity, "
      "float drag, float mass_threshold, int[] wall_kind, int[] wall_band, bool clamp, int tiles=1) "
      "-> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
  // `steps` substep_elastic steps in one call (csrc/rollout.cpp): one op and one autograd node for a stretch of
  // steps. Its backward takes the trajectory: each step's x and F (steps each), each step's v and C and the final
  // ones (steps + 1 each), and returns the gradients substep_elastic_backward does, summed over the steps for mu,
  // lam, mass and vol.
  m.def(
      "rollout_elastic(Tensor x, Tensor v, Tensor C, Tensor F, Tensor mu, Tensor lam, Tensor material, Tensor mass, "
      "Tensor vol, float[] origin, float dx, int[] res, int order, float dt, float[] gravity, float drag, "
      "float mass_threshold, int[] wall_kind, int[] wall_band, bool clamp, int tiles, int steps) "
      "-> (Tensor, Tensor, Tensor, Tensor)");
  m.def(
      "rollout_elastic_backward(Tensor grad_x, Tensor grad_v, Tensor grad_C, Tensor grad_F, Tensor[] xs, "
      "Tensor[] vs, Tensor[] Cs, Tensor[] Fs, Tensor mu, Tensor lam, Tensor material, Tensor mass, Tensor vol, "
      "float[] origin, float dx, int[] res, int order, float dt, float[] gravity, float drag, float mass_threshold, "
      "int[] wall_kind, int[] wall_band, bool clamp, int tiles) "
      "-> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
}
