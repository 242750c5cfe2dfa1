#!/bin/bash
# Copy a study's run files (config, summary, metrics, oracle and each finished adaptation's
# summary and metrics; no checkpoints, transitions or figures) from RUNS into OUT, for the
# study's report to read from the checkout:
#   scripts/copy_run_files.sh RUNS OUT [GLOB]
# GLOB picks the run directories in RUNS (default *); links (such as runs/latest) and
# directories without a summary.json (a fit that did not finish) are left out.
set -euo pipefail
[[ $# -ge 2 && $# -le 3 ]] || { echo "usage: copy_run_files.sh RUNS OUT [GLOB]" >&2; exit 2; }
for run in "$1"/${3:-*}; do
  [[ -d $run && ! -L $run && -f $run/summary.json ]] || continue
  out=$2/$(basename "$run")
  mkdir -p "$out"
  cp "$run"/{config.yaml,summary.json,metrics.jsonl,oracle.json} "$out"/
  for adapted in "$run"/adapt/*/; do
    [ -f "$adapted/summary.json" ] || continue  # an adaptation that did not finish
    mkdir -p "$out/adapt/$(basename "$adapted")"
    cp "$adapted"/{summary.json,metrics.jsonl} "$out/adapt/$(basename "$adapted")"/
  done
done
