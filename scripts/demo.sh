#!/usr/bin/env bash
# Set up .venv/ and run the main job on bundled data: fit a material, then render a preview of the fit.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
mkdir -p out
.venv/bin/brdffit fit data_synthetic/red_plastic.csv --model cook_torrance,ggx,lambert -o out/red_plastic.fit.json
.venv/bin/brdffit render out/red_plastic.fit.json --compare -o out/red_plastic.png --exr out/red_plastic.exr
echo "preview: out/red_plastic.png"
