#!/usr/bin/env bash
# The README's main job: set up .venv, start predictor_node on the bundled model, replay a sample bag into it
# in real time with its recorded future motor speeds as the plan (~/planned_controls), print forecast accuracy
# beside constant velocity and hold position, fly the same path in closed loop (RotorPy, lockstep: SE(3) and
# the planner on the bundled planner model), and write out/demo/forecast_vs_real.png. Extra arguments go to
# `lhdyn demo` (e.g. --bag bags/flight_000_lemniscate --seconds 10, --controls held, --no-fly).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
exec .venv/bin/lhdyn demo "$@"
