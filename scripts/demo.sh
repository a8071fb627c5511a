#!/usr/bin/env bash
# The README's main job: set up .venv, start predictor_node on the bundled model, replay a sample bag into it
# in real time with its recorded future motor speeds as the plan (~/planned_controls), print forecast accuracy
# beside constant velocity and hold position, and write out/demo/forecast_vs_real.png. Extra arguments go to
# `lhdyn demo` (e.g. --bag bags/flight_000_lemniscate --seconds 10, --controls held).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
exec .venv/bin/lhdyn demo "$@"
