#!/usr/bin/env bash
# Set up .venv/ and run the test suite (unit tests, CLI tests and notebooks) on the newest JAX, then the fitting
# tests on the oldest JAX supported (scripts/test_oldest_jax.sh); CI runs exactly this.
# The full-size versions of the sweeps (marked slow, about 8 more minutes on 2 cores) run with --all.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh test
export MPLBACKEND=Agg
marks=(-m "not slow")
if [[ "${1:-}" == "--all" ]]; then
    marks=()
    shift
fi
# test files side by side in one worker per core (at most 4), each file's tests in one worker, so that they share
# its compiled functions: 356 s against 604 s in one process on 2 cores (the same 627 tests, warm caches)
workers=$(.venv/bin/python -c "import os; print(max(1, min(4, len(os.sched_getaffinity(0)))))")
.venv/bin/python -m pytest -q --nbmake -n "$workers" --dist loadfile --durations=15 "${marks[@]}" tests notebooks "$@"
bash scripts/test_oldest_jax.sh
