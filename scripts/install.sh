#!/usr/bin/env bash
# Installs mpmtorch and what it needs on a fresh CPU machine: torch 2.13.0 (CPU), the Python dependencies, and the
# C++ extension built in place against that torch. A plain `pip install -e .` (build isolation on) builds against
# the same torch too (see build_backend/mpmtorch_backend.py); --no-build-isolation here only skips creating the
# isolated build environment, since the build tools (setuptools, wheel, ninja) are installed just above.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
"$PY" -m pip install --quiet --disable-pip-version-check "torch==2.13.0"
"$PY" -m pip install --quiet --disable-pip-version-check numpy "hydra-core>=1.3" hydra-joblib-launcher tensorboard \
    pillow tqdm "moviepy<2" matplotlib trimesh pytest "pytest-xdist==3.8.0" setuptools wheel ninja "pot==0.9.7"
# The studio (mpmtorch[studio]): NiceGUI, and Playwright to drive the system Chromium in its browser tests.
"$PY" -m pip install --quiet --disable-pip-version-check "nicegui==3.18.0" playwright
"$PY" -m pip install --quiet --disable-pip-version-check --no-build-isolation --no-deps -e .
# --with-sweeps: the sweep launchers (the `ray` and `slurm` extras) that tests/test_sweeps.py runs on.
# hydra-ray-launcher 1.2.2 pins cloudpickle<3 for its AWS launcher only, while joblib 1.6 (the joblib launcher) needs
# cloudpickle>=3: the plugin goes in without its pins, beside the Ray it needs.
# --with-peers: Warp and Taichi (the `peers` extra), for the peer benchmark and its float64 agreement test.
for option in "$@"; do
    case "$option" in
        --with-sweeps)
            "$PY" -m pip install --quiet --disable-pip-version-check "ray[default]==2.61.0" "submitit==1.5.4" \
                "hydra-submitit-launcher==1.2.0"
            "$PY" -m pip install --quiet --disable-pip-version-check --no-deps "hydra-ray-launcher==1.2.2" ;;
        --with-peers)
            "$PY" -m pip install --quiet --disable-pip-version-check "warp-lang==1.19.0" "taichi==1.7.4" ;;
        *) echo "install.sh: unknown option $option (known: --with-sweeps, --with-peers)" >&2; exit 2 ;;
    esac
done
# pyenv serves console scripts through shims, made by a rehash.
if command -v pyenv >/dev/null 2>&1; then pyenv rehash || true; fi
"$PY" -c "import mpmtorch; print('mpmtorch', mpmtorch.__version__, 'built and importable')"
command -v mpmtorch-morph >/dev/null 2>&1 || echo "note: mpmtorch-morph is not on PATH; run it as: $PY -m mpmtorch.app.morph"
