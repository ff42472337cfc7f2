#!/usr/bin/env bash
# Create .venv/ in the checkout and install brdffit with its test tools (idempotent).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
stamp=.venv/.brdffit-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q -e ".[test]"
    touch "$stamp"
fi
# exported StableHLO modules of every built-in model's fit functions (brdffit/_exported/, about 1.5 minutes the
# first time, a second when current): a first fit compiles them without tracing; stale ones are replaced
.venv/bin/python -m brdffit.prebuild || echo "brdffit: the exported modules were not built: first fits trace their functions" >&2
