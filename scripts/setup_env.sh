#!/usr/bin/env bash
# Create (or reuse) .venv with the pinned dependencies and lhdyn_ros installed in editable mode.
# Everything comes from the package registries; torch==2.13.0 is the CPU build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.lhdyn-requirements
want=$(sha256sum requirements.txt setup.py | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  # pip byte-compiles every installed file (16,000, on one core: about 3/4 of its CPU time here), though the
  # project's processes import a fifth of them; so none is compiled here, and what the project imports is
  # compiled by importing it: every lhdyn_ros module, and in a second process at once the parts its
  # commands and tests load lazily. The rest compiles on first import (scripts/test.sh lets Python keep it).
  .venv/bin/python -m pip install -q --no-compile -r requirements.txt
  .venv/bin/python -m pip install -q --no-deps --no-build-isolation -e .
  PYTHONDONTWRITEBYTECODE= .venv/bin/python -c 'import pkgutil, importlib, lhdyn_ros
for m in pkgutil.walk_packages(lhdyn_ros.__path__, "lhdyn_ros."): importlib.import_module(m.name)' &
  PYTHONDONTWRITEBYTECODE= .venv/bin/python -c 'import ray.tune, rotorpy, numba, onnx, onnxruntime, pytest, xdist
import torch.utils.tensorboard, torch.onnx' || true
  wait $! || true
  echo "$want" > "$stamp"
fi
echo "lhdyn_ros environment ready: $(pwd)/.venv (${SECONDS} s)"
