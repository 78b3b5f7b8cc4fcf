#!/usr/bin/env bash
# Builds the sdist and the wheel, installs the wheel into a fresh virtual environment (no source
# tree, no editable install) and runs scripts/wheel_smoke.py there, from a folder outside the checkout.
# Usage: bash scripts/check_wheel.sh   (with the project's venv active: it has setuptools and build)
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT

python -m build --no-isolation --sdist --wheel --outdir "$WORK/dist" "$ROOT" > "$WORK/build.log" 2>&1 \
  || { cat "$WORK/build.log"; exit 1; }
ls "$WORK/dist"
python -m venv "$WORK/venv"
# torch first, as the README says (it keeps pip from pulling a CUDA build); then the wheel with the
# labelling app's extra, gymnasium for Pendulum and httpx for starlette's TestClient.
"$WORK/venv/bin/pip" install -q torch==2.13.0
WHEEL="$(ls "$WORK"/dist/*.whl)"
"$WORK/venv/bin/pip" install -q "$WHEEL[human]" "gymnasium>=1.0,<1.5" "httpx>=0.27,<1"
cd "$WORK"
"$WORK/venv/bin/python" "$ROOT/scripts/wheel_smoke.py" --source-tree "$ROOT"
