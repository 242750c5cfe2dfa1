#!/bin/bash
# Copy the study's run files (no checkpoints, no transitions, no figures) from RUNS into OUT
# (default docs/results/detector/runs/), which analyze.py reads.
#   usage: docs/results/detector/copy_runs.sh RUNS [OUT]
set -euo pipefail
here=$(dirname "$0")
for run in "$1"/seed*; do
  out=${2:-$here/runs}/$(basename "$run")
  mkdir -p "$out"
  cp "$run"/{config.yaml,summary.json,metrics.jsonl,oracle.json} "$out"/
  for adapted in "$run"/adapt/*/; do
    [ -f "$adapted/summary.json" ] || continue  # an adaptation that did not finish
    mkdir -p "$out/adapt/$(basename "$adapted")"
    cp "$adapted"/{summary.json,metrics.jsonl} "$out/adapt/$(basename "$adapted")"/
  done
done
