#!/bin/bash
# The CoT ablation on the `spatial` suite over seeds and visual-CoT teachers, one training and
# one evaluation at a time, each result kept as soon as it lands (a finished report is not
# redone): what `dualcot demo --ablation --seeds 0,1,2 --teachers depth,pointmap --suite spatial
# --minutes 0 --steps 1600 --eval-episodes 10` trains, as separate commands. Then
# `dualcot sim compare runs/abl` prints the tables (docs/experiments/ablations.md).
#
#   STEPS=1600 SEEDS="0 1 2" VARIANTS="none visual-depth visual-pointmap" scripts/ablation-spatial.sh
set -u
cd "$(dirname "$0")/.."
B=${BIN:-target/release/dualcot}
S=${STEPS:-1600}
D=${OUT:-runs/abl}
DEPTH='model.teacher={ kind = "depth", camera = "observation.images.depth", patch = 8, standardize = true }'
PM='model.teacher={ kind = "pointmap", camera = "observation.images.depth", patch = 8 }'
for v in ${VARIANTS:-none visual-depth visual-pointmap linguistic both-depth both-pointmap}; do
  for seed in ${SEEDS:-0 1 2}; do
    O=$D/seed-$seed
    mkdir -p "$O"
    if [ ! -f "$O/demos/meta/info.json" ]; then
      "$B" sim record --suite spatial --episodes-per-task 20 --resolution 64 --seed "$seed" \
        --out "$O/demos" --overwrite > "$O/record.log" 2>&1 || { echo "recording seed $seed failed"; exit 1; }
    fi
    [ -f "$O/report-$v/report.json" ] && continue
    args=(--config configs/sim_demo.toml --overwrite --set "data.dataset=$O/demos"
      --set "output.dir=$O/train-$v" --set "optim.steps=$S" --set "optim.seed=$seed"
      --set "model.cot=${v%%-*}")
    case $v in *-depth) args+=(--set "$DEPTH") ;; *-pointmap) args+=(--set "$PM") ;; esac
    echo "$(date +%T) seed $seed $v: training"
    "$B" train "${args[@]}" > "$O/train-$v.log" 2>&1 || { echo "training $v seed $seed failed: $O/train-$v.log"; continue; }
    echo "$(date +%T) seed $seed $v: evaluating"
    "$B" sim eval --policy "$O/train-$v" --suite spatial --episodes 10 --seed $((20 + seed)) \
      --baseline none --out "$O/report-$v" > "$O/eval-$v.log" 2>&1 || { echo "evaluating $v seed $seed failed: $O/eval-$v.log"; continue; }
    echo "   $(cat "$O/report-$v/summary.json")"
  done
done
