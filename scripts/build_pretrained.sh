#!/usr/bin/env bash
# Rebuild the bundled model lhdyn_ros/pretrained/compact_tcn.pt and its evaluation table from scratch:
# simulate 30 minutes of RotorPy flights, convert them, train the compact decoupled TCN (H 20, U 10) and the
# MLP H 1 U 1 comparison on CPU, evaluate both on the test flights (coupled protocol, 60 steps) against the
# constant-velocity and physics baselines. About 25 min on 2 cores (simulation ~6 with 2 jobs, TCN training ~14, MLPs ~3, evaluation ~1).
# Usage: bash scripts/build_pretrained.sh [WORKDIR]   (default /tmp/lhdyn_pretrained; nothing is kept there)
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)
WORK=${1:-/tmp/lhdyn_pretrained}
LHDYN="$REPO/.venv/bin/lhdyn"
OUT="$REPO/lhdyn_ros/pretrained"
mkdir -p "$WORK" "$OUT"
cd "$WORK"

[ -f sim30/manifest.json ] || nice -n 10 "$LHDYN" simulate -o sim30 --minutes 30 --seed 3 --jobs 2 --quiet
[ -f ds30/dataset.json ] || nice -n 10 "$LHDYN" bag2dataset sim30 -o ds30 --quiet

# the bundled model: body-frame velocity, attitude detached from the velocity loss
# (docs/training.md, "Known kinematics in the structure")
nice -n 10 "$LHDYN" train --dataset ds30 --out run_tcn --preset compact --encoder tcn --predictor decoupled \
    --attitude-frame body --velocity-frame body --detach-attitude --out-lr-scale 0.03 \
    --iterations 3200 --batch 512 --eval-every 400 --seed 0 --threads 2 --quiet
# the MLP H 1 U 1 comparisons: the paper's parametrization, and the bundled model's options
nice -n 10 "$LHDYN" train --dataset ds30 --out run_mlp_h1u1 --preset compact --encoder mlp --predictor decoupled \
    --history 1 --unroll 1 --iterations 3500 --batch 512 --eval-every 500 --seed 0 --threads 2 --quiet
nice -n 10 "$LHDYN" train --dataset ds30 --out run_mlp_h1u1_kin --preset compact --encoder mlp \
    --predictor decoupled --attitude-frame body --velocity-frame body --detach-attitude \
    --out-lr-scale 0.03 --history 1 --unroll 1 --iterations 3500 --batch 512 --eval-every 500 --seed 0 \
    --threads 2 --quiet

cp run_tcn/model.pt "$OUT/compact_tcn.pt"
nice -n 10 "$LHDYN" evaluate --model "$OUT/compact_tcn.pt" --label "TCN H20 U10 (bundled)" \
    --model run_mlp_h1u1/model.pt --label "MLP H1 U1 (paper's)" \
    --model run_mlp_h1u1_kin/model.pt --label "MLP H1 U1 (bundled's options)" \
    --dataset ds30 --split test --horizon 60 --protocol coupled --baselines constant,physics --threads 2 --quiet \
    --json "$OUT/compact_tcn_eval.json" --markdown "$OUT/compact_tcn_eval.md" --plots "$WORK/plots"
echo "wrote $OUT/compact_tcn.pt, $OUT/compact_tcn_eval.md, $OUT/compact_tcn_eval.json (plots in $WORK/plots)"
