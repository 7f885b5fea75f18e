#!/usr/bin/env bash
# Copies the models shipped in src/keto/checkpoints from a `keto benchmark` folder (RESULTS.md
# names the run): for each task, the last round of KETO's and End-to-End's own self-supervised
# loops on train/hammer + train/other. end-to-end-raw loads End-to-End's model. The data and
# warm-start paths in config.json are written relative to the benchmark folder, so the package
# names no folder of the machine that trained it.
#   scripts/ship_models.sh OUT [ROUND]      (ROUND: the last round of the run, default 1)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: scripts/ship_models.sh BENCHMARK_FOLDER [ROUND]}
round=${2:-1}
for task in hammer push reach; do
  for method in keto end-to-end; do
    src="$out/train/$task-all/$method/model-$round"
    dst="src/keto/checkpoints/$task"
    [ "$method" = keto ] || dst="$dst/$method"
    [ -f "$src/model.safetensors" ] || { echo "ship_models.sh: $src has no model.safetensors" >&2; exit 2; }
    mkdir -p "$dst"
    cp "$src/model.safetensors" "$dst/"
    python3 - "$src/config.json" "$dst/config.json" "$out" <<'PY'
import json, os, sys
src, dst, out = sys.argv[1], sys.argv[2], os.path.abspath(sys.argv[3])
config = json.load(open(src))
rel = lambda p: os.path.relpath(p, out) if isinstance(p, str) and os.path.isabs(p) else p
config["data"] = [rel(p) for p in config.get("data", [])]
if config.get("warm_start"):
    config["warm_start"] = rel(config["warm_start"])
json.dump(config, open(dst, "w"), indent=2)
open(dst, "a").write("\n")
PY
  done
done
