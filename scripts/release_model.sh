#!/usr/bin/env bash
# The default model's release after a training segment: export -> study (and its MC threshold)
# -> evaluate -> fit the pick risk -> silent-fault sweep -> 3D check -> INT8 quantization and its
# gate. Every step records its command in the model card or its report.
#
#   scripts/release_model.sh VERSION [RUN_DIR]       (data/ from `mmrnet sim`, README)
set -euo pipefail
cd "$(dirname "$0")/.."
VERSION=${1:?usage: scripts/release_model.sh VERSION [RUN_DIR]}
RUN=${2:-runs/default}
MMRNET=${MMRNET:-.venv/bin/mmrnet}
MODEL=models/mmrnet_default.onnx

# The weights are rounded to float16 before export, so the committed weights reproduce the ONNX.
# Served at any camera shape (since 0.4.3): the graph gets a dynamic input whatever the trunk.
"$MMRNET" export --checkpoint "$RUN/last.pt" --dynamic-input --out "$MODEL" --version "$VERSION" \
  --verify data/val --weights models/mmrnet_default.weights.pt
# The study of the paper's claims on the new weights (comparison variants from runs/study where
# trained). It chooses the MC policy's threshold on val-novel by the rule the pick risk's
# operating point follows; the release stops here unless the service already defaults to it,
# so every step below (fit-risk's MC comparison, the fault sweep) measures the served policy.
"$MMRNET" study --runs runs/study --checkpoint default=models/mmrnet_default.weights.pt \
  --data-root data --out docs/study --limit 100 --train-scenes 100 --fault-scenes 25 \
  --require-service-default
"$MMRNET" eval --onnx "$MODEL" --data data/test data/test-novel data/train --limit 200 \
  --out "$RUN/eval" --card models/mmrnet_default.json
# Fitted on the shifted validation split, measured on splits it never saw.
"$MMRNET" fit-risk --onnx "$MODEL" --fit data/val-novel --report data/test-novel data/test \
  --card models/mmrnet_default.json
"$MMRNET" fault-sweep --onnx "$MODEL" --data data/test-novel --limit 40 \
  --out docs/study/silent_faults
# 3D pick points against the simulator's ground truth on data/test-3d (made as docs/api.md says).
"$MMRNET" geometry-eval --onnx "$MODEL" --data data/test-3d --card models/mmrnet_default.json
# INT8, quantized from the float model and gated against it on the test split: its card says
# whether it passed and why; a model that fails the gate is not shipped (its file is removed).
INT8=models/mmrnet_default.int8.onnx
# The depth trunk stays in float: quantized, it cost model 0.4.1 4.5 depth-only and 1.8 fused
# mask AP on the test split (0.4.0 lost 0.6 and 0.1); in float, 0.0 and 0.1.
"$MMRNET" quantize --onnx "$MODEL" --out "$INT8" --calibration data/val data/val-novel \
  --float-nodes /depth/
"$MMRNET" eval --onnx "$INT8" --data data/test data/test-novel --limit 200 \
  --out "$RUN/eval-int8" --card models/mmrnet_default.int8.json
if "${MMRNET%/mmrnet}/python" -c 'import json, sys
gate = json.load(open(sys.argv[1]))["quantization"]["quality_gate"]
sys.exit(0 if gate and gate["passed"] else 1)' models/mmrnet_default.int8.json; then
  "$MMRNET" fit-risk --onnx "$INT8" --fit data/val-novel --report data/test-novel data/test \
    --card models/mmrnet_default.int8.json
else
  echo "INT8 quality gate failed (models/mmrnet_default.int8.md): not shipping $INT8" >&2
  rm -f "$INT8"
fi
