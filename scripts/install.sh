#!/usr/bin/env bash
# Installs mpmtorch and what it needs on a fresh CPU machine: torch 2.13.0 (CPU), the Python dependencies, and the
# C++ extension built against that torch (--no-build-isolation: an isolated build would fetch another torch).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
"$PY" -m pip install --quiet --disable-pip-version-check "torch==2.13.0"
"$PY" -m pip install --quiet --disable-pip-version-check numpy "hydra-core>=1.3" hydra-joblib-launcher tensorboard \
    pillow tqdm "moviepy<2" matplotlib trimesh pytest setuptools wheel ninja "pot==0.9.7"
"$PY" -m pip install --quiet --disable-pip-version-check --no-build-isolation --no-deps -e .
# pyenv serves console scripts through shims, made by a rehash.
if command -v pyenv >/dev/null 2>&1; then pyenv rehash || true; fi
"$PY" -c "import mpmtorch; print('mpmtorch', mpmtorch.__version__, 'built and importable')"
command -v mpmtorch-morph >/dev/null 2>&1 || echo "note: mpmtorch-morph is not on PATH; run it as: $PY -m mpmtorch.app.morph"
