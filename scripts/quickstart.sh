#!/usr/bin/env bash
# Quickstart: each step prints what it did. `make quickstart` runs this with QUICKSTART_DIR set.
set -euo pipefail
cd "$(dirname "$0")/.."
QUICKSTART_DIR=${QUICKSTART_DIR:-runs/quickstart}
PYTHON=${PYTHON:-.venv/bin/python}

echo "== 1. collect demonstrations: 5 reach episodes (1024-point clouds + RGB) into $QUICKSTART_DIR/data"
# Rerunning resumes: a complete store is left as it is.
"$PYTHON" -m lift3dvla.cli collect --tasks reach --episodes 5 --out "$QUICKSTART_DIR/data" --seed 0 --no-progress
