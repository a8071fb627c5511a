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
  # pip byte-compiles every installed file on one core (about 3/4 of its CPU time here); compileall does the
  # same work on every core afterwards (-j 0). Files that are not valid Python (some packages ship such test
  # data) fail to compile under pip too and are skipped the same way.
  .venv/bin/python -m pip install -q --no-compile -r requirements.txt
  .venv/bin/python -m compileall -qq -j 0 .venv/lib/python*/site-packages || true
  .venv/bin/python -m pip install -q --no-deps --no-build-isolation -e .
  echo "$want" > "$stamp"
fi
echo "lhdyn_ros environment ready: $(pwd)/.venv"
