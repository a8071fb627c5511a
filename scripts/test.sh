#!/usr/bin/env bash
# Set up the environment, lint, and run the test suite (the README's test command; .ci/run calls it).
# Extra arguments go to pytest, e.g. `bash scripts/test.sh -m "not slow"`. test/conftest.py keeps all DDS
# traffic of the tests on 127.0.0.1, on domains of each test process's own.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
if ! .venv/bin/ruff check --quiet --output-format concise .; then
  echo "lint failed: ruff check . reports the lines above (rules: [tool.ruff] in pyproject.toml);" \
       "fix them (.venv/bin/ruff check --fix . fixes the ones marked [*]), then re-run" >&2
  exit 1
fi
# the suite's processes keep the bytecode of modules they import that scripts/setup_env.sh did not compile
unset PYTHONDONTWRITEBYTECODE
# LHDYN_TEST_WORKERS pytest-xdist processes (default 2; 0 runs in this one), each module's tests in one of
# them (its module fixtures built once), modules in the order test/conftest.py gives (slow ones first)
exec .venv/bin/python -m pytest -n "${LHDYN_TEST_WORKERS:-2}" --dist loadfile --no-loadscope-reorder "$@"
