// The one schema block of mpmtorch: every op and its backward op. Backends register their implementations next to
// their kernels (csrc/cpu/*.cpp, csrc/cuda/*.cpp) through the glue written once per op family (csrc/glue/). Autograd and fake (meta) kernels are registered in Python
// (mpmtorch/ops/functions.py). Importing the extension module only loads these registrations; it exports no functions.
#include <Python.h>
#include <torch/library.h>

#include <vector>

#include "op_status.h"

namespace mpmtorch {

Status& thread_status() {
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
}
