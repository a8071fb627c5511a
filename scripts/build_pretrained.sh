#!/usr/bin/env bash
# Rebuild the bundled model lhdyn_ros/pretrained/compact_tcn.pt and its tables from scratch, on CPU:
#   1. simulate and convert the regime benchmark (benchmarks/regimes.py build): 30 min of training flights
#      over every training regime (train-mixture), the test regimes, and 12 min of an unseen vehicle;
#   2. train the compact decoupled TCN (H 20, U 10) with the physics prior and its observer on train-mixture,
#      and the MLP H1 U1 comparisons (the paper's parametrization, and the bundled model's options but the
#      observer, which needs a history);
#   3. evaluate on train-mixture's test flights (compact_tcn_eval.md/.json) and on every test regime
#      (compact_tcn_regimes.md/.json), then splice the tables into the docs (scripts/update_docs_tables.py).
# Every step whose output exists is skipped, so a killed build resumes. About 90 min on 2 free cores
# (simulation ~25, TCN ~20, MLPs ~10, evaluation ~5).
# Usage: bash scripts/build_pretrained.sh [WORKDIR]   (default /tmp/lhdyn_pretrained)
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)
WORK=${1:-/tmp/lhdyn_pretrained}
PY="$REPO/.venv/bin/python"
LHDYN="$REPO/.venv/bin/lhdyn"
OUT="$REPO/lhdyn_ros/pretrained"
DATA="$WORK/data"
mkdir -p "$WORK" "$OUT"
export OMP_NUM_THREADS=1

nice -n 10 "$PY" "$REPO/benchmarks/regimes.py" build --out "$DATA" --jobs 2
DS="$DATA/ds/train-mixture"
cd "$WORK"

train() {  # train RUN ARGS...: skipped when RUN finished (history.json written at the end)
  local run=$1; shift
  [ -f "$run/history.json" ] || nice -n 10 "$LHDYN" train --dataset "$DS" --out "$run" --preset compact \
      --predictor decoupled --batch 512 --seed 0 --threads 1 --quiet --resume "$@"
}
# the bundled model (docs/training.md: "Known kinematics in the structure", the log loss, the regime table)
train run_tcn --parametrisation bundled --encoder tcn --history 20 --unroll 10 --iterations 2000 --eval-every 250
# the MLP H 1 U 1 comparisons: the paper's parametrization, and the bundled model's options but the observer
train run_mlp_h1u1 --parametrisation paper --encoder mlp --history 1 --unroll 1 --iterations 3500 --eval-every 500
train run_mlp_h1u1_kin --parametrisation bundled --no-observer --encoder mlp --history 1 --unroll 1 \
    --iterations 3500 --eval-every 500

cp run_tcn/model.pt "$OUT/compact_tcn.pt"
nice -n 10 "$LHDYN" evaluate --model "$OUT/compact_tcn.pt" --label "TCN H20 U10 (bundled)" \
    --model run_mlp_h1u1/model.pt --label "MLP H1 U1 (paper's)" \
    --model run_mlp_h1u1_kin/model.pt --label "MLP H1 U1 (bundled's options)" \
    --dataset "$DS" --split test --horizon 60 --protocol coupled --threads 1 --quiet \
    --json "$OUT/compact_tcn_eval.json" --markdown "$OUT/compact_tcn_eval.md" --plots "$WORK/plots"
nice -n 10 "$PY" "$REPO/benchmarks/regimes.py" run --out "$DATA" --model "$OUT/compact_tcn.pt" \
    --label "bundled" --fit train-mixture --json "$OUT/compact_tcn_regimes.json" \
    --markdown "$OUT/compact_tcn_regimes.md" --summary "$OUT/compact_tcn_regimes_summary.md" > /dev/null
"$PY" "$REPO/scripts/update_docs_tables.py"
echo "wrote $OUT/compact_tcn.pt and its tables (compact_tcn_eval.md/.json, compact_tcn_regimes.md/.json)"
