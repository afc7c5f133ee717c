#!/usr/bin/env bash
# Install the serving runtime (no torch) and run the service on the bundled default model.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${VENV:-.venv-serve}
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q .
# A non-editable install cannot see the repository: point it at the bundled model and dashboard.
export MMRNET_MODEL_PATH=${MMRNET_MODEL_PATH:-$PWD/models/mmrnet_default.onnx}
export MMRNET_DASHBOARD_DIR=${MMRNET_DASHBOARD_DIR:-$PWD/dashboard}
exec "$VENV/bin/mmrnet" serve "$@"
