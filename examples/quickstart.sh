#!/usr/bin/env bash
# Train a field on the built-in torus, then compare autodiff and polynomial-fit normals
# and compute mean curvature. Needs no file from outside the repository.
#   bash examples/quickstart.sh [OUTDIR]
set -euo pipefail
out=${1:-runs/quickstart}
hnf=${HNF:-.venv/bin/hnf}
mkdir -p "$out"
$hnf train --shape torus -o "$out/torus.ckpt" --force
# the report of a field trained on an analytic shape holds errors against the exact normals
$hnf normals "$out/torus.ckpt" -m ad -o "$out/normals-ad.h5" --force --quiet --json | grep -A3 '"normals"'
$hnf normals "$out/torus.ckpt" --sigma 1e-2 -o "$out/normals-polyfit.ply" --force --quiet --json | grep -A3 '"normals"'
$hnf curvature "$out/torus.ckpt" --sigma 2e-2 -o "$out/mean-curvature.ply" --force --quiet
echo "open $out/normals-polyfit.ply and $out/mean-curvature.ply in MeshLab"
