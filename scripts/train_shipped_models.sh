#!/usr/bin/env bash
# Reproduces the keypoint generators shipped in src/keto/checkpoints (see RESULTS.md):
# one self-supervised run per task on train/hammer + train/other, then the last round's model is
# copied into the package. About 11 minutes per task on a 2-core machine.
set -euo pipefail
cd "$(dirname "$0")/.."
for task in push hammer reach; do
  .venv/bin/keto selfsup --task "$task" --rounds 3 --episodes-per-round 400 --eval-episodes 100 \
      --iterations 2000 --workers 2 --explore 0.2 --seed 0 --out "runs/selfsup-$task" --quiet
  mkdir -p "src/keto/checkpoints/$task"
  cp "runs/selfsup-$task/model-2/config.json" "runs/selfsup-$task/model-2/model.safetensors" \
     "src/keto/checkpoints/$task/"
done
