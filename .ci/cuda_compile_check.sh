#!/usr/bin/env bash
# Compile-and-link check of the CUDA kernels (csrc/cuda/*.cu), for CI on machines without a GPU.
#
# Skips (exit 0) where nvcc is absent. Otherwise builds mpmtorch._C with CUDA against the CUDA torch wheel in a
# venv of its own (created once, reused while it holds torch 2.14.1), out of tree: the checkout's own CPU build and
# build/ are never touched. Fails (non-zero) if compiling or linking fails, or if the built library lacks the CUDA
# kernels or their dispatcher registrations.
#
# Environment (all optional):
#   MPMTORCH_NVCC          nvcc to use (default /usr/local/cuda-13.0/bin/nvcc; CUDA_HOME is its toolkit root, not
#                          /usr/local, whose bin/nvcc is only a wrapper script)
#   MPMTORCH_CUDA_VENV     venv holding the CUDA torch wheel (default /tmp/mpmtorch-cuda-venv; about 5.4 GB)
#   TORCH_CUDA_ARCH_LIST   GPU architectures to compile for (default 9.0, the H100; there is no GPU to detect here,
#                          and an empty list makes torch.utils.cpp_extension fail with an IndexError)
#   MPMTORCH_CUDA_BUILD_DIR  where the out-of-tree build goes (default /tmp/mpmtorch-cuda-build; emptied at the start
#                          of each run and kept afterwards, so scripts/gpu_check.sh or a person can use the .so)
#   MAX_JOBS               parallel compile jobs (default: the number of cores)
set -euo pipefail

NVCC="${MPMTORCH_NVCC:-/usr/local/cuda-13.0/bin/nvcc}"
if [ ! -x "$NVCC" ]; then
  echo "CUDA compile check skipped: nvcc not found"
  exit 0
fi

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${MPMTORCH_CUDA_VENV:-/tmp/mpmtorch-cuda-venv}"
TORCH_PIN="2.14.1"
start=$(date +%s)

venv_ok() {
  # Compares the release as a tuple of ints (never as text); a CPU-only torch in the venv does not count.
  [ -x "$VENV/bin/python" ] && "$VENV/bin/python" - "$TORCH_PIN" <<'PY' 2>/dev/null
import sys
import torch
want = tuple(int(p) for p in sys.argv[1].split("."))
have = tuple(int(p) for p in torch.__version__.split("+")[0].split(".")[:3])
sys.exit(0 if have == want and torch.version.cuda is not None else 1)
PY
}

if venv_ok; then
  echo "cuda_compile_check: reusing $VENV (torch $TORCH_PIN with CUDA)"
else
  # The CUDA torch venv needs ~5.4 GB plus pip's temporary copies; on a machine without that much free disk the
  # check is skipped with a message rather than failing CI half-way through an install.
  free_kb=$(df -Pk "$(dirname "$VENV")" | awk 'NR == 2 {print $4}')
  if [ "${free_kb:-0}" -lt $((9 * 1024 * 1024)) ]; then
    echo "CUDA compile check skipped: only $((free_kb / 1024 / 1024)) GB free under $(dirname "$VENV"), the CUDA" \
         "torch venv needs about 9 GB (set MPMTORCH_CUDA_VENV to a roomier place)"
    exit 0
  fi
  echo "cuda_compile_check: creating $VENV with torch==$TORCH_PIN (CUDA wheel, about 5.4 GB from the local index)"
  rm -rf "$VENV"
  python3 -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q "torch==$TORCH_PIN" numpy setuptools wheel ninja > "$VENV.pip.log" 2>&1 ||
    { tail -n 40 "$VENV.pip.log"; echo "cuda_compile_check: pip install into $VENV failed" >&2; exit 1; }
  venv_ok || { echo "cuda_compile_check: $VENV does not hold torch $TORCH_PIN with CUDA after install" >&2; exit 1; }
fi
echo "cuda_compile_check: venv ready after $(( $(date +%s) - start )) s"

PY="$VENV/bin/python"
SITE="$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
export CUDA_HOME="$(cd "$(dirname "$NVCC")/.." && pwd)"
export PATH="$CUDA_HOME/bin:$VENV/bin:$PATH"
export TORCH_CUDA_ARCH_LIST="${TORCH_CUDA_ARCH_LIST:-9.0}"
export MPMTORCH_CUDA_EXTRA_INCLUDE="$SITE/nvidia/cu13/include"
export MPMTORCH_CUDA=1
# No CPU kernel level: this check is about the CUDA kernels and their glue in _C (the CPU levels are compiled by
# the CPU build and the packaging check). With the baseline level (and debug info) it took 291 s on a 2-core
# machine, without either 98 s.
export MPMTORCH_CPU_LEVELS=none
export MAX_JOBS="${MAX_JOBS:-$(nproc)}"
[ -d "$MPMTORCH_CUDA_EXTRA_INCLUDE" ] || { echo "cuda_compile_check: $MPMTORCH_CUDA_EXTRA_INCLUDE missing" >&2; exit 1; }

# Out of tree: a copy of the sources in a folder of its own, so nothing in the checkout changes.
WORK="${MPMTORCH_CUDA_BUILD_DIR:-/tmp/mpmtorch-cuda-build}"
if [ -e "$WORK" ] && [ ! -e "$WORK/.mpmtorch-cuda-build" ]; then
  echo "cuda_compile_check: $WORK exists and is not a build folder of this script; refusing to empty it" >&2
  exit 1
fi
rm -rf "$WORK"
mkdir -p "$WORK/src"
touch "$WORK/.mpmtorch-cuda-build"
cp -r "$REPO/csrc" "$REPO/mpmtorch" "$REPO/setup.py" "$REPO/pyproject.toml" "$WORK/src/"
find "$WORK/src/mpmtorch" -name '*.so' -delete

build_start=$(date +%s)
(cd "$WORK/src" && "$PY" setup.py -q build_ext --build-temp "$WORK/temp" --build-lib "$WORK/lib") \
  > "$WORK/build.log" 2>&1 || { cat "$WORK/build.log"; echo "cuda_compile_check: CUDA build FAILED" >&2; exit 1; }
# Warnings located in the CUDA sources, one line each; the others (the CPU sources') show in the CPU build.
grep -E "csrc/cuda/[^ ]*: *warning" "$WORK/build.log" | sed "s#$WORK/src/##" | sort -u | head -40 || true
echo "cuda_compile_check: $(grep -c "warning" "$WORK/build.log" || true) warning lines in all; log: $WORK/build.log"
echo "cuda_compile_check: compiled in $(( $(date +%s) - build_start )) s"

SO="$(find "$WORK/lib" -name '_C*.so' | head -n 1)"
[ -n "$SO" ] || { echo "cuda_compile_check: no _C*.so was produced" >&2; exit 1; }

# Device code is there, and the host side registered every kernel: nvcc's registration code keeps each kernel's
# mangled name (<length><name>) as a string, whether or not the fatbin is compressed.
# (Via a file: with pipefail, `readelf | grep -q` fails at random when grep exits first and readelf gets SIGPIPE.)
readelf -S "$SO" > "$WORK/sections.txt"
grep -q nv_fatbin "$WORK/sections.txt" || { echo "cuda_compile_check: $SO has no .nv_fatbin section" >&2; exit 1; }
strings -a "$SO" > "$WORK/strings.txt"
missing=0
for kernel in cell_key_cuda_kernel p2g_cuda_kernel p2g_backward_cuda_kernel g2p_cuda_kernel g2p_backward_cuda_kernel \
              p2g_mass_cuda_kernel p2g_mass_backward_cuda_kernel stress_cuda_kernel stress_backward_cuda_kernel \
              grid_update_cuda_kernel grid_update_backward_cuda_kernel advect_cuda_kernel \
              substep_g2p_backward_cuda_kernel; do
  if ! grep -q "${#kernel}${kernel}" "$WORK/strings.txt"; then
    echo "cuda_compile_check: kernel ${kernel} not found in $SO" >&2
    missing=1
  fi
done
[ "$missing" = 0 ] || exit 1
echo "cuda_compile_check: all 13 kernel families present in $SO"

# Linked: the library loads against the CUDA torch (no GPU needed) and registers a CUDA kernel for every op.
(cd "$WORK/lib" && "$PY" - <<'PY')
import torch
import mpmtorch._C  # noqa: F401  (the CUDA build in the build folder, not the checkout's)

ops = ["p2g", "p2g_backward", "g2p", "g2p_backward", "p2g_mass", "p2g_mass_backward", "kirchhoff_stress",
       "kirchhoff_stress_backward", "substep", "substep_backward", "substep_elastic", "substep_elastic_backward"]
missing = [op for op in ops if not torch._C._dispatch_has_kernel_for_dispatch_key(f"mpmtorch::{op}", "CUDA")]
if missing:
    raise SystemExit(f"cuda_compile_check: no CUDA kernel registered for {missing}")
print(f"cuda_compile_check: CUDA kernels registered for all {len(ops)} ops")
PY

echo "CUDA extension compiled and linked: $SO (total $(( $(date +%s) - start )) s)"
