// The status a kernel reports instead of an error message: what went wrong (kind), in which argument, and at which
// particle (or node). Kernels on both backends return it; the glue (csrc/glue/) raises it as a ValueError and
// keeps it for the ops layer, which turns it into a typed exception (mpmtorch/ops/errors.py) from these fields,
// never from the message text. The numbering is part of the op contract: mpmtorch/ops/errors.py holds the same two
// tables (tests/test_op_status.py checks them against the kernels).
#pragma once

#include <cstdint>

namespace mpmtorch {

enum class StatusKind : int64_t {
  kOk = 0,
  kOutOfGrid = 1,        // a particle's B-spline stencil leaves the grid (finite position)
  kNonFiniteInput = 2,   // a particle input holds NaN/inf
  kNonFiniteOutput = 3,  // the op produced NaN/inf
  kUndefinedStress = 4,  // the material's stress is undefined for this F (neo-Hookean with J <= 0)
  kInvalidMaterial = 5,  // a material id outside the built-in table
};

// The argument a status refers to (an input, or an output of the op).
enum class StatusArg : int64_t { kNone = 0, kX = 1, kF = 2, kMaterial = 3, kVNew = 4, kCNew = 5, kFNew = 6 };

struct Status {
  StatusKind kind = StatusKind::kOk;
  StatusArg argument = StatusArg::kNone;
  int64_t index = -1;  // particle index (or node index for grid arguments); -1 with kOk

  bool ok() const { return kind == StatusKind::kOk; }
  static Status at(StatusKind kind, StatusArg argument, int64_t index) { return {kind, argument, index}; }
};

}  // namespace mpmtorch
