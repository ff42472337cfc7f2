#!/usr/bin/env bash
# Set up .venv/ and run the test suite (unit tests, CLI tests and notebooks); CI runs exactly this.
# The full-size versions of the sweeps (marked slow, about 8 more minutes on 2 cores) run with --all.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MPLBACKEND=Agg
marks=(-m "not slow")
if [[ "${1:-}" == "--all" ]]; then
    marks=()
    shift
fi
exec .venv/bin/python -m pytest -q --nbmake "${marks[@]}" tests notebooks "$@"
