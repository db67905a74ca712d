#!/usr/bin/env bash
# Scripted render: fit the built-in synthetic material, write a one-object scene and render a
# light circling it (frames orbit_0000.png ...). Usage: scripts/orbit_render.sh [OUT_DIR] [FRAMES]
set -euo pipefail
out=${1:-orbit_out}
frames=${2:-8}
py=${PYTHON:-.venv/bin/python}
mkdir -p "$out"
"$py" -m torchbtf fit synthetic:64 -o "$out/material.npz" --clusters 8 --levels 2 --periodic --quiet
cat > "$out/scene.json" <<JSON
{
  "width": 256, "height": 256,
  "camera": {"position": [0.0, -1.2, 1.6], "target": [0.0, 0.0, 0.0], "yfov": 40.0},
  "lights": [{"type": "directional", "direction": [0.5, 0.0, 0.8], "intensity": 1.5}],
  "objects": [{"model": "material.npz", "mesh": "grid", "extent": 1.0, "grid": 96,
               "height_scale": 0.01, "size": [256, 256]}]
}
JSON
"$py" -m torchbtf render "$out/scene.json" -o "$out/orbit.png" --frames "$frames" --quiet
ls "$out"
