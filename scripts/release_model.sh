#!/usr/bin/env bash
# The default model's release after a training segment: export -> evaluate -> fit the pick risk
# -> silent-fault sweep. Every step records its command in the model card or its report.
#
#   scripts/release_model.sh VERSION [RUN_DIR]       (data/ from `mmrnet sim`, README)
set -euo pipefail
cd "$(dirname "$0")/.."
VERSION=${1:?usage: scripts/release_model.sh VERSION [RUN_DIR]}
RUN=${2:-runs/default}
MMRNET=${MMRNET:-.venv/bin/mmrnet}
MODEL=models/mmrnet_default.onnx

# The weights are rounded to float16 before export, so the committed weights reproduce the ONNX.
"$MMRNET" export --checkpoint "$RUN/last.pt" --out "$MODEL" --version "$VERSION" \
  --verify data/val --weights models/mmrnet_default.weights.pt
"$MMRNET" eval --onnx "$MODEL" --data data/test data/test-novel data/train --limit 200 \
  --out "$RUN/eval" --card models/mmrnet_default.json
# Fitted on the shifted validation split, measured on splits it never saw.
"$MMRNET" fit-risk --onnx "$MODEL" --fit data/val-novel --report data/test-novel data/test \
  --card models/mmrnet_default.json
"$MMRNET" fault-sweep --onnx "$MODEL" --data data/test-novel --limit 40 \
  --out docs/study/silent_faults
