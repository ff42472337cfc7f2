#!/usr/bin/env bash
# Set up .venv/ and run the whole test suite (unit tests, CLI tests and notebooks).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MPLBACKEND=Agg
exec .venv/bin/python -m pytest -q --nbmake tests notebooks "$@"
