#!/usr/bin/env bash
# Render the bunny field's surface with autodiff, finite-difference and polynomial-fit
# normals beside the mesh itself, with per-pixel angle-error panels, and print the
# mean pixel errors and the wall time.
#   bash examples/render_bunny.sh [CKPT] [MESH] [OUT.png] [RESOLUTION]
# The JSON report goes to $REPORT (default: OUT with .json). `make render` runs it on
# runs/bunny.ckpt, which `make runs/bunny.ckpt` trains when missing.
set -euo pipefail
ckpt=${1:-runs/bunny.ckpt}
mesh=${2:-../shared/meshes/bunny.obj}
out=${3:-runs/render-bunny.png}
res=${4:-512}
hnf=${HNF:-.venv/bin/hnf}
python=${PYTHON:-.venv/bin/python}
mkdir -p "$(dirname "$out")"
report=${REPORT:-${out%.png}.json}
mkdir -p "$(dirname "$report")"
start=$(date +%s.%N)
$hnf render "$ckpt" --methods ad,fd,polyfit --reference "$mesh" --shade specular --resolution "$res" \
    -o "$out" --force --json > "$report"
end=$(date +%s.%N)
$python - "$report" "$start" "$end" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
wall = float(sys.argv[3]) - float(sys.argv[2])
print(f"{r['output']}: {r['resolution']}, {r['pixels_hit']} pixels on the surface, wall time {wall:.1f} s "
      f"(hnf's own timer {r['seconds']:.1f} s; tracing {r['trace']['seconds']:.1f} s)")
for name, row in r["methods"].items():
    print(f"  {name:8s} mean pixel error {row['mean_error_deg']:6.2f} deg  median {row['median_error_deg']:5.2f}  "
          f"normals {row['seconds']:6.1f} s")
print(f"report: {sys.argv[1]}")
PY
