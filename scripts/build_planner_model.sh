#!/usr/bin/env bash
# Rebuild the bundled planner model lhdyn_ros/pretrained/compact_tcn_planner.pt: four DAgger rounds of
# benchmarks/dagger.py from the bundled model (docs/planning.md, "Fine-tuning on the planner's own flights"):
# each round flies the learned planner on the current model in RotorPy (lockstep), adds its flights to the
# earlier rounds', and fine-tunes the network on all of them with the physics prior kept. A round whose run
# finished (run/history.json) is skipped, so a killed build resumes. About 70 min on 2 free cores. A rebuild
# follows the recipe, not the bytes (other flights, other weights): judge it on `benchmarks/closed_loop.py
# --set validation --model <it>`, never on the held-out set.
# Usage: bash scripts/build_planner_model.sh [WORKDIR]   (default /tmp/lhdyn_planner)
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)
WORK=${1:-/tmp/lhdyn_planner}
PY="$REPO/.venv/bin/python"
mkdir -p "$WORK"
export OMP_NUM_THREADS=1

round() {  # round N ARGS...: benchmarks/dagger.py --out WORK/dagger<N>, skipped when its run finished
  local n=$1; shift
  [ -f "$WORK/dagger$n/run/history.json" ] || nice -n 10 "$PY" "$REPO/benchmarks/dagger.py" \
      --out "$WORK/dagger$n" --jobs 2 "$@"
}
round 1 --planner w_max_rate=0 --iterations 600
for n in 2 3 4; do
  p=$((n - 1))
  round "$n" --init "$WORK/dagger$p/run/model.pt" --extra 8 --aggregate "$WORK/dagger$p/dataset" --iterations 800
done
cp "$WORK/dagger4/run/model.pt" "$REPO/lhdyn_ros/pretrained/compact_tcn_planner.pt.tmp"
mv "$REPO/lhdyn_ros/pretrained/compact_tcn_planner.pt.tmp" "$REPO/lhdyn_ros/pretrained/compact_tcn_planner.pt"
echo "wrote lhdyn_ros/pretrained/compact_tcn_planner.pt (round 4 of $WORK/dagger1..4)"
