#!/usr/bin/env bash
# Installed-package checks, run from outside the repository in a fresh virtual environment:
#  1. `python -m build` (build isolation on) makes an sdist holding what a wheel build needs (the in-tree backend,
#     csrc/, the configs) and, from that sdist, a wheel: the in-tree backend compiles against the torch of the
#     invoking python3 (the one scripts/install.sh set up, with the pinned torch); no torch is installed into the
#     isolated build environments, and the wheel names its variant (+torch<version>.cpu) and records its torch;
#  2. the wheel installs into a fresh venv beside the pinned torch, and there mpmtorch-morph and mpmtorch-simulate
#     run at a tiny size and a slice of the tests passes, from a folder outside the repository (the configs and the
#     extension ship inside the package);
#     the wheel holds the CPU kernels of the default x86-64 levels (baseline, avx2), the baseline ones and _C use
#     no AVX registers (tests/test_cpu_kernels.py), and the levels agree with baseline to rounding;
#  3. under a mismatched torch (simulated: the running torch reports another version) `import mpmtorch` refuses with
#     the one sentence that names both versions, before loading the extension.
# Each step prints its running time. The wheel build is a full compile (about 3 min of a 2-core machine); the fresh
# venv's torch comes from pip's cache or find-links (no download where the machine keeps the wheel locally).
set -euo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
TORCH_PIN="2.13.0"
PY_HOST="${PYTHON:-python3}"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
t0=$(date +%s)
step() { echo "check_installed_package: $1 ($(( $(date +%s) - t0 )) s)"; }
quiet_pip() { "$@" --quiet --disable-pip-version-check > "$tmp/pip.log" 2>&1 || { tail -n 40 "$tmp/pip.log"; return 1; }; }

# 1. The sdist, then the wheel built from it, both with build isolation. (Not from the checkout: its build/ folder
# would shadow the `build` package.)
cd "$tmp"
"$PY_HOST" -c "import build" 2>/dev/null || quiet_pip "$PY_HOST" -m pip install build
"$PY_HOST" -m build --outdir "$tmp/dist" "$REPO" > "$tmp/build.log" 2>&1 || { cat "$tmp/build.log"; exit 1; }
sdist=$(ls "$tmp"/dist/mpmtorch-*.tar.gz)
tar -tzf "$sdist" > "$tmp/sdist.txt"
for f in build_backend/mpmtorch_backend.py setup.py pyproject.toml MANIFEST.in csrc/ops.cpp mpmtorch/__init__.py \
         mpmtorch/configs/morph.yaml; do
  grep -q "^mpmtorch-[^/]*/$f\$" "$tmp/sdist.txt" || { echo "check_installed_package: $f missing from $sdist" >&2; exit 1; }
done
[ "$(grep -c '^mpmtorch-[^/]*/csrc/include/.*\.h$' "$tmp/sdist.txt")" -gt 0 ] ||
  { echo "check_installed_package: no csrc/include headers in $sdist" >&2; exit 1; }
if grep -E '\.so$|_build_info\.py$' "$tmp/sdist.txt"; then
  echo "check_installed_package: build products in $sdist" >&2; exit 1
fi
grep -q "mpmtorch build: compiling against the target environment's torch" "$tmp/build.log" ||
  { cat "$tmp/build.log"; echo "check_installed_package: the build did not report the torch it used" >&2; exit 1; }
if grep -iE "^(Collecting|Processing|Installing packages).*torch" "$tmp/build.log"; then
  echo "check_installed_package: an isolated build environment got a torch of its own" >&2; exit 1
fi
wheel=$(ls "$tmp"/dist/mpmtorch-*.whl)
case "$(basename "$wheel")" in
  mpmtorch-*+torch${TORCH_PIN}.cpu-*.whl) ;;
  *) echo "check_installed_package: $(basename "$wheel") does not name its variant (+torch${TORCH_PIN}.cpu)" >&2; exit 1 ;;
esac
"$PY_HOST" -m zipfile -l "$wheel" > "$tmp/wheel.txt"
grep -q "mpmtorch/_build_info.py" "$tmp/wheel.txt" ||
  { echo "check_installed_package: $wheel lacks mpmtorch/_build_info.py" >&2; exit 1; }
# Portable: the CPU kernels of the default x86-64 levels, chosen at import from the CPU's features.
for level in baseline avx2; do
  grep -q "mpmtorch/_cpu_${level}\." "$tmp/wheel.txt" ||
    { echo "check_installed_package: $wheel lacks the ${level} CPU kernels (mpmtorch/_cpu_${level}*.so)" >&2; exit 1; }
done
step "python -m build made $(basename "$sdist") (backend, csrc/, configs) and $(basename "$wheel")"

python3 -m venv "$tmp/venv"
PY="$tmp/venv/bin/python"
quiet_pip "$PY" -m pip install "torch==$TORCH_PIN"
step "fresh venv with torch $TORCH_PIN"
quiet_pip "$PY" -m pip install "$wheel" pytest
step "wheel and its dependencies installed"

mkdir "$tmp/run"
cd "$tmp/run"
"$PY" -c "import mpmtorch, mpmtorch._C, sys; assert mpmtorch.__file__.startswith('$tmp/venv/'), mpmtorch.__file__"
# The console scripts, as a user runs them (configs found inside the installed package).
"$tmp/venv/bin/mpmtorch-morph" quality=draft output_root="$tmp/out" sim.n_cells=16 sim.steps=20 optim.max_iterations=1 \
    logging.progress=false > "$tmp/morph.log" 2>&1 || { cat "$tmp/morph.log"; exit 1; }
test -f "$tmp/out/morph/metrics.json" && test -d "$tmp/out/morph/tensorboard"
"$tmp/venv/bin/mpmtorch-simulate" output_root="$tmp/out" sim.n_cells=16 sim.steps=10 > "$tmp/simulate.log" 2>&1 ||
  { cat "$tmp/simulate.log"; exit 1; }
test -f "$tmp/out/simulate/final.npz"
step "mpmtorch-morph (quality=draft, 16 cells) and mpmtorch-simulate ran from the installed wheel"

# A slice of the tests, copied out of the repository so that only the installed package can be imported.
cp -r "$REPO/tests" "$REPO/README.md" "$tmp/run/"  # tests/test_sim_api.py runs the README's example
"$PY" -m pytest -q -p no:cacheprovider tests/test_packaging.py tests/test_cpu_kernels.py tests/test_ops_bad_input.py tests/test_sim_api.py \
    > "$tmp/pytest.log" 2>&1 || { cat "$tmp/pytest.log"; exit 1; }
step "tests from outside the repository: $(tail -n 1 "$tmp/pytest.log")"

# 3. A mismatched torch, simulated: the installed extension was built against torch $TORCH_PIN.
if "$PY" -c "import torch; torch.__version__ = '2.12.1+cpu'; import mpmtorch" > "$tmp/mismatch.log" 2>&1; then
  echo "check_installed_package: import mpmtorch under a mismatched torch did not refuse" >&2; exit 1
fi
sentence=$(tail -n 1 "$tmp/mismatch.log")
built="the compiled extension was built with torch ${TORCH_PIN}+cpu"
case "$sentence" in
  *"TorchMismatchError: mpmtorch: $built"*"but this environment has torch 2.12.1+cpu"*"pip install"*) ;;
  *) cat "$tmp/mismatch.log"; echo "check_installed_package: unexpected refusal under a mismatched torch" >&2; exit 1 ;;
esac
step "mismatched torch refused: ${sentence#*TorchMismatchError: }"
echo "installed-package check passed in $(( $(date +%s) - t0 )) s"
