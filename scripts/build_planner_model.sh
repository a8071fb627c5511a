#!/usr/bin/env bash
# Rebuild the bundled planner model lhdyn_ros/pretrained/compact_tcn_planner.pt (docs/planning.md, "Fine-tuning
# on the planner's own flights"): DAgger rounds of benchmarks/dagger.py from the bundled model. Each round
# flies the learned planner on the current model in RotorPy (lockstep), adds its flights to the earlier
# rounds', and fine-tunes the network on all of them with the physics prior kept. Rounds 1-4 one after the
# other; round 5d from round 4 (dithered flights, the control-response penalty) trained with seeds 0-6, and
# round 6 from the best of them (benchmarks/choose_model.py on the validation references) with seeds 0-3;
# round 7 from choose_model.py's pick among round 6's seeds and round 5d's, with twelve slow flights added
# (dagger.py --slow) and seeds 0-3 keeping their last weights (lhdyn train --keep last), and round 8 the same
# way from the pick among round 7's seeds and round 6's, with the eight extra flights as well; the model kept
# is choose_model.py's pick among round 8's seeds and round 7's pick. A step whose output exists is skipped,
# so a killed build resumes. About 4.5 h on 2 free cores. A rebuild follows the recipe, not
# the bytes (other flights, other weights); it is never judged on the held-out set.
# Usage: bash scripts/build_planner_model.sh [WORKDIR]   (default out: out/dagger1 ... out/dagger8)
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)
WORK=${1:-out}
PY="$REPO/.venv/bin/python"
mkdir -p "$WORK"
export OMP_NUM_THREADS=1
PENALISED="--parametrisation bundled --eval-every 100 --no-refit-prior --response-weight 10"

round() {  # round N ARGS...: benchmarks/dagger.py --out WORK/dagger<N>, skipped when its run finished
  local n=$1; shift
  [ -f "$WORK/dagger$n/run/history.json" ] || nice -n 10 "$PY" "$REPO/benchmarks/dagger.py" \
      --out "$WORK/dagger$n" --jobs 2 "$@"
}
seeds() {  # seeds N INIT TRAIN_ARGS S...: round N's fine-tune again with each seed S (WORK/dagger<N>/run_sS)
  local n=$1 init=$2 train_args=$3; shift 3
  for s in "$@"; do
    local run="$WORK/dagger$n/run_s$s" resume=""
    [ -f "$run/history.json" ] && continue
    [ -f "$run/last.pt" ] && resume=--resume
    nice -n 10 "$REPO/.venv/bin/lhdyn" train --dataset "$WORK/dagger$n/dataset" --out "$run" --init "$init" \
        --iterations 800 --batch 256 --threads 1 --quiet $train_args --seed "$s" $resume
  done
}
choose() {  # choose NAME RUN...: benchmarks/choose_model.py's pick, its table in WORK/NAME.md
  local name=$1; shift
  nice -n 10 "$PY" "$REPO/benchmarks/choose_model.py" "$@" --jobs 2 --markdown "$WORK/$name.md" | tail -n 1
}

round 1 --planner w_max_rate=0 --iterations 600
for n in 2 3 4; do
  p=$((n - 1))
  round "$n" --init "$WORK/dagger$p/run/model.pt" --extra 8 --aggregate "$WORK/dagger$p/dataset" --iterations 800
done
round 5 --init "$WORK/dagger4/run/model.pt" --extra 8 --iterations 800
round 5d --init "$WORK/dagger4/run/model.pt" --extra 8 --dither 25 --aggregate "$WORK/dagger5/dataset" \
    --iterations 800 --train-args "$PENALISED"
seeds 5d "$WORK/dagger4/run/model.pt" "$PENALISED" 1 2 3 4 5 6
best5=$(choose choice_round5 "$WORK/dagger5d/run" "$WORK"/dagger5d/run_s{1,2,3,4,5,6})
round 6 --init "$best5" --extra 8 --dither 25 --aggregate "$WORK/dagger5d/dataset" --iterations 800 \
    --train-args "$PENALISED"
seeds 6 "$best5" "$PENALISED" 1 2 3
best6=$(choose choice_round6 "$(dirname "$best5")" "$WORK/dagger6/run" "$WORK"/dagger6/run_s{1,2,3})
round 7 --init "$best6" --slow 12 --dither 25 --aggregate "$WORK/dagger6/dataset" --iterations 800 \
    --train-args "$PENALISED --keep last"
seeds 7 "$best6" "$PENALISED --keep last" 1 2 3
best7=$(choose choice_round7 "$(dirname "$best6")" "$WORK/dagger7/run" "$WORK"/dagger7/run_s{1,2,3})
round 8 --init "$best7" --extra 8 --slow 12 --dither 25 --aggregate "$WORK/dagger7/dataset" --iterations 800 \
    --train-args "$PENALISED --keep last"
seeds 8 "$best7" "$PENALISED --keep last" 1 2 3
best=$(choose choice_round8 "$(dirname "$best7")" "$WORK/dagger8/run" "$WORK"/dagger8/run_s{1,2,3})
cp "$best" "$REPO/lhdyn_ros/pretrained/compact_tcn_planner.pt.tmp"
mv "$REPO/lhdyn_ros/pretrained/compact_tcn_planner.pt.tmp" "$REPO/lhdyn_ros/pretrained/compact_tcn_planner.pt"
echo "wrote lhdyn_ros/pretrained/compact_tcn_planner.pt ($best; the choices in $WORK/choice_round5.md, choice_round6.md, choice_round7.md, choice_round8.md)"
