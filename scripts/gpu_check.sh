#!/usr/bin/env bash
# GPU check of the CUDA kernels, for a machine with an NVIDIA GPU (written for one H100, 16 cores): builds
# mpmtorch._C with CUDA in place, runs tests/test_cuda.py (CUDA vs CPU for every op, gradcheck, a rollout), runs
# the benchmark on the GPU, and, where compute-sanitizer exists, a few small tests under memcheck. Prints
# everything; a few minutes in total. Run from anywhere: `bash scripts/gpu_check.sh`.
#
# Needs on that machine:
#   - python (>= 3.10; $PYTHON, default python3) with a CUDA build of torch (2.14.1+cu130 is what CI compiles
#     against; any torch whose torch.version.cuda matches nvcc's major version works), numpy and pytest; ninja is
#     optional (faster build);
#   - nvcc of that CUDA major version: $CUDA_HOME/bin/nvcc, else nvcc on PATH, else /usr/local/cuda*/bin/nvcc;
#     and a C++ compiler (g++);
#   - or, without nvcc, a prebuilt extension: MPMTORCH_PREBUILT_SO=path/to/_C*.so, built by
#     .ci/cuda_compile_check.sh against the same torch (it leaves one in /tmp/mpmtorch-cuda-build/lib/mpmtorch/;
#     copy it under the repository, e.g. build/prebuilt/, so it can travel with the working tree).
# Environment (optional): TORCH_CUDA_ARCH_LIST (default: the GPU's own, as torch detects it), MAX_JOBS (default:
#   cores), MPMTORCH_BENCH_ARGS (extra arguments of `python -m mpmtorch.bench --device cuda`),
#   MPMTORCH_GPU_CHECK_SANITIZER=0 to skip the compute-sanitizer step, MPMTORCH_GPU_CHECK_DRY_RUN=1 to go through
#   the steps on a machine without a GPU (build and registration only mean something there; the tests skip).
#   Logs also go to $OUT (or /tmp) as gpu_check.log.
set -uo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"
PY="${PYTHON:-python3}"
LOG_DIR="${OUT:-/tmp}"
LOG="$LOG_DIR/gpu_check.log"
mkdir -p "$LOG_DIR"
exec > >(tee "$LOG") 2>&1
start=$(date +%s)
status=0
step() { echo; echo "=== $* ($(( $(date +%s) - start )) s)"; }

step "machine"
nvidia-smi || echo "gpu_check: nvidia-smi not found"
nproc
"$PY" - <<'PY' || { echo "gpu_check: needs a python with torch (a CUDA build); set PYTHON"; exit 1; }
import sys, torch
print("python", sys.version.split()[0], "torch", torch.__version__, "torch CUDA", torch.version.cuda)
print("cuda available:", torch.cuda.is_available(),
      "device:", torch.cuda.get_device_name(0) if torch.cuda.is_available() else None)
if torch.version.cuda is None:
    sys.exit("gpu_check: this torch has no CUDA (a CPU-only build); set PYTHON to one with a CUDA build")
if not torch.cuda.is_available():
    import os
    if os.environ.get("MPMTORCH_GPU_CHECK_DRY_RUN") != "1":
        sys.exit("gpu_check: no GPU is visible to torch")
    print("gpu_check: DRY RUN without a GPU")
PY

step "build mpmtorch._C with CUDA (in place)"
# Without a GPU torch cannot detect the architecture (an empty list fails the build with an IndexError).
[ "${MPMTORCH_GPU_CHECK_DRY_RUN:-0}" = 1 ] && export TORCH_CUDA_ARCH_LIST="${TORCH_CUDA_ARCH_LIST:-9.0}"
find_nvcc() {
  if [ -n "${CUDA_HOME:-}" ] && [ -x "$CUDA_HOME/bin/nvcc" ]; then echo "$CUDA_HOME/bin/nvcc"; return; fi
  local n
  n="$(command -v nvcc || true)"
  # /usr/local/bin/nvcc may be a wrapper script; follow it to the toolkit's own nvcc.
  if [ -n "$n" ] && [ -f "$n" ] && [ "$(head -c 2 "$n")" = '#!' ]; then
    n="$(grep -o '/[^ "]*/bin/nvcc' "$n" | head -n 1)"
  fi
  if [ -n "$n" ] && [ -x "$n" ]; then echo "$n"; return; fi
  for d in /usr/local/cuda /usr/local/cuda-*; do
    if [ -x "$d/bin/nvcc" ]; then echo "$d/bin/nvcc"; return; fi
  done
}
NVCC="$(find_nvcc)"
rm -f mpmtorch/_C*.so
if [ -n "$NVCC" ]; then
  export CUDA_HOME="$(cd "$(dirname "$NVCC")/.." && pwd)"
  export PATH="$CUDA_HOME/bin:$PATH"
  "$NVCC" --version | tail -n 2
  SITE="$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
  for inc in "$SITE"/nvidia/cu*/include; do
    [ -d "$inc" ] && export MPMTORCH_CUDA_EXTRA_INCLUDE="$inc"
  done
  export MPMTORCH_CUDA=1
  export MAX_JOBS="${MAX_JOBS:-$(nproc)}"
  build_start=$(date +%s)
  if ! "$PY" setup.py -q build_ext --inplace > "$LOG_DIR/gpu_check_build.log" 2>&1; then
    tail -n 80 "$LOG_DIR/gpu_check_build.log"
    echo "gpu_check: the CUDA build FAILED (full log: $LOG_DIR/gpu_check_build.log)"
    exit 1
  fi
  echo "built in $(( $(date +%s) - build_start )) s"
elif [ -n "${MPMTORCH_PREBUILT_SO:-}" ]; then
  echo "gpu_check: nvcc not found; using the prebuilt $MPMTORCH_PREBUILT_SO"
  cp "$MPMTORCH_PREBUILT_SO" mpmtorch/
else
  echo "gpu_check: nvcc not found (set CUDA_HOME) and no MPMTORCH_PREBUILT_SO given"
  exit 1
fi
"$PY" - <<'PY' || exit 1
import torch
import mpmtorch  # noqa: F401
ops = ["p2g", "p2g_backward", "g2p", "g2p_backward", "p2g_mass", "p2g_mass_backward", "kirchhoff_stress",
       "kirchhoff_stress_backward", "substep", "substep_backward"]
missing = [op for op in ops if not torch._C._dispatch_has_kernel_for_dispatch_key(f"mpmtorch::{op}", "CUDA")]
if missing:
    raise SystemExit(f"gpu_check: no CUDA kernel registered for {missing}")
print("CUDA kernels registered for all", len(ops), "ops")
PY

step "tests/test_cuda.py"
timeout 420 "$PY" -m pytest -q -rs tests/test_cuda.py -p no:cacheprovider || status=1

step "benchmark on the GPU"
if [ -f mpmtorch/bench/ops.py ]; then
  # shellcheck disable=SC2086
  timeout 180 "$PY" -m mpmtorch.bench --device cuda ${MPMTORCH_BENCH_ARGS:-} || status=1
else
  echo "gpu_check: mpmtorch/bench/ops.py is not in this tree; benchmark skipped"
fi

step "compute-sanitizer memcheck on small tests"
SANITIZER="$(command -v compute-sanitizer || true)"
[ -z "$SANITIZER" ] && [ -n "${CUDA_HOME:-}" ] && [ -x "$CUDA_HOME/bin/compute-sanitizer" ] &&
  SANITIZER="$CUDA_HOME/bin/compute-sanitizer"
if [ "${MPMTORCH_GPU_CHECK_SANITIZER:-1}" = 0 ]; then
  echo "skipped (MPMTORCH_GPU_CHECK_SANITIZER=0)"
elif [ -z "$SANITIZER" ]; then
  echo "compute-sanitizer not found; skipped"
else
  timeout 240 "$SANITIZER" --tool memcheck --error-exitcode 99 "$PY" -m pytest -q -p no:cacheprovider \
    tests/test_cuda.py -k "out_of_grid or one_cell or (substep_and_backward and float64)" || status=1
fi

step "done: $([ "$status" = 0 ] && echo OK || echo FAILED)"
exit "$status"
