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
    pillow tqdm "moviepy<2" matplotlib trimesh pytest setuptools wheel ninja
# The studio (mpmtorch[studio]): NiceGUI, and Playwright to drive the system Chromium in its browser tests.
"$PY" -m pip install --quiet --disable-pip-version-check "nicegui==3.18.0" playwright
"$PY" -m pip install --quiet --disable-pip-version-check --no-build-isolation --no-deps -e .
# pyenv serves console scripts through shims, made by a rehash.
if command -v pyenv >/dev/null 2>&1; then pyenv rehash || true; fi
"$PY" -c "import mpmtorch; print('mpmtorch', mpmtorch.__version__, 'built and importable')"
command -v mpmtorch-morph >/dev/null 2>&1 || echo "note: mpmtorch-morph is not on PATH; run it as: $PY -m mpmtorch.app.morph"
