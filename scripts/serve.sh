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
exec "$VENV/bin/mmrnet" serve "$@"
