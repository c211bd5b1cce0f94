#!/usr/bin/env bash
# Set up gsffs in a local virtual environment (.venv): CPU PyTorch 2.13.0 first (so pip does
# not pull a multi-GB CUDA build), then gsffs itself with its test tools. Idempotent.
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv"
  "$PY" -m venv .venv
fi
VPY=.venv/bin/python
if ! "$VPY" -c "import torch" >/dev/null 2>&1; then
  echo "[setup] installing CPU torch 2.13.0"
  "$VPY" -m pip install -q --upgrade pip
  "$VPY" -m pip install -q torch==2.13.0
fi
echo "[setup] installing gsffs (editable) and its dependencies"
"$VPY" -m pip install -q -e ".[dev,dinov2,viewer,serve]"
"$VPY" -c "import gsffs, torch, numba, pycolmap; print('[setup] ok: gsffs', gsffs.__version__, '| torch', torch.__version__, '| numba', numba.__version__, '| pycolmap', pycolmap.__version__)"
# The numba kernels compile on first use (minutes on a 2-core CPU) and are cached beside the
# code: compile them now, once, rather than in the user's first run.
echo "[setup] compiling the CPU kernels (once; cached)"
.venv/bin/gsffs warm-up --quiet
