#!/usr/bin/env bash
# Train a field on the built-in torus, then compare autodiff and polynomial-fit normals
# and compute mean curvature; end with a short summary. Needs no file from outside the
# repository.
#   bash examples/quickstart.sh [OUTDIR]
set -euo pipefail
out=${1:-runs/quickstart}
hnf=${HNF:-.venv/bin/hnf}
python=${PYTHON:-python3}   # the summary needs only the standard library
mkdir -p "$out"
echo "training a field on the exact torus SDF (progress below; how long it takes: docs/benchmarks.md#headline-figures)"
$hnf train --shape torus -o "$out/torus.ckpt" --force --json > "$out/train.json"
# each run writes NAME.report.json beside its output; for a field trained on an analytic
# shape it holds the errors against the exact normals and mean curvature
echo "normals by autodiff and by the polynomial fit, then mean curvature"
$hnf normals "$out/torus.ckpt" -m ad -o "$out/normals-ad.h5" --force --quiet > /dev/null
$hnf normals "$out/torus.ckpt" --sigma 1e-2 -o "$out/normals-polyfit.ply" --force --quiet > /dev/null
$hnf curvature "$out/torus.ckpt" --sigma 2e-2 -o "$out/mean-curvature.ply" --force --quiet > /dev/null
"$python" examples/demo_summary.py "$out"
