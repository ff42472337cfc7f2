#!/usr/bin/env bash
# The fitting tests on the oldest JAX that pyproject.toml allows, in .venv-oldest-jax/ (the main suite runs on
# the newest JAX the registry offers, in .venv/).  scripts/test.sh runs this after the main suite.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
min=$("$PY" - <<'PYEOF'
import re, tomllib
deps = tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]
print(next(re.match(r"jax\s*>=\s*([0-9.]+)", d).group(1) for d in deps if re.match(r"jax\s*>=", d)))
PYEOF
)
venv=.venv-oldest-jax
if [ ! -x "$venv/bin/python" ]; then
    "$PY" -m venv "$venv"
fi
stamp="$venv/.installed-jax-$min"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    "$venv/bin/python" -m pip install -q --upgrade pip
    "$venv/bin/python" -m pip install -q -e . "pytest>=8" "hypothesis>=6.100" "jax==$min" "jaxlib==$min"
    touch "$stamp"
fi
"$venv/bin/python" -c "import jax, sys; sys.exit(0 if jax.__version__ == '$min' else f'jax {jax.__version__}, not $min')"
echo "fitting tests on jax $min (the oldest supported)"
export MPLBACKEND=Agg
exec "$venv/bin/python" -m pytest -q -p no:cacheprovider -m "not slow" tests/test_fitting.py "$@"
