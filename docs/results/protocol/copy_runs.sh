#!/bin/bash
# Copy the finished protocol runs' per-run files (no checkpoints, no transitions) from the
# sweep's root into this checkout: copy_runs.sh SWEEP_ROOT [DEST]
# (DEST defaults to docs/results/protocol/runs; a run counts as finished once evaluated).
set -euo pipefail
src=$1
dest=$(realpath -m "${2:-$(dirname "$0")/runs}")
for run in "$src"/*_seed*/; do
  [ -f "$run/evaluation.json" ] || continue
  out="$dest/$(basename "$run")"
  (cd "$run" && find . -type f ! -name checkpoint.pt ! -name '*.tmp' ! -path './transitions/*' \
     -exec install -D -m 644 {} "$out/{}" \;)
done
ls "$dest"
