#!/usr/bin/env bash
# Create .venv/ in the checkout and install brdffit into it (idempotent): `setup.sh` for the program alone (what
# scripts/demo.sh needs), `setup.sh test` with the test and docs tools as well (scripts/test.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
extras=""
if [[ "${1:-}" == "test" ]]; then
    extras="[test]"
fi
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
stamp=".venv/.brdffit-installed${extras:+-test}"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q -e ".$extras"
    touch "$stamp"
fi
