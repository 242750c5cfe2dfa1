#!/bin/bash
# Copy the finished protocol runs' per-run files (no checkpoints, no transitions) from the
# sweep's root into this checkout: copy_runs.sh SWEEP_ROOT [DEST]
# (DEST defaults to docs/results/protocol/runs; a run counts as finished once evaluated).
set -euo pipefail
src=$1
dest=${2:-$(dirname "$0")/runs}
for run in "$src"/*_seed*/; do
  [ -f "$run/evaluation.json" ] || continue
  rsync -a --exclude checkpoint.pt --exclude transitions --exclude '*.tmp' "$run" "$dest/$(basename "$run")/"
done
ls "$dest"
