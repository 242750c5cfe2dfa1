#!/bin/bash
# Test-time settings on the validation split: each fit adapted on `validation`, one episode per
# task, under each variant below, in a copy of its run directory that differs in those settings
# alone (checkpoint and config; the copies' checkpoints are not committed).
#   docs/results/adapt_settings/sweep.sh OUT_DIR RUN_DIR...
# OUT_DIR/<run>_<variant>/ gets each copy; GHP_PYRO names the ghp-pyro command (default: the
# one on the PATH). A copy whose adaptation finished is skipped, so the script resumes.
# VARIANTS (default the three below) gives others, separated by ";", each "NAME MULTIPLIER
# EVERY [PENALTY]" (adapt.lr_multiplier, adapt.every and adapt.done_penalty; no PENALTY keeps
# the run's), e.g.
#   VARIANTS="m5_penalty0 5 10 0" docs/results/adapt_settings/sweep.sh OUT RUN...
set -euo pipefail
[[ $# -ge 2 ]] || { echo "usage: sweep.sh OUT_DIR RUN_DIR..." >&2; exit 2; }
out=$1; shift
ghp=${GHP_PYRO:-ghp-pyro}
variants=("m5 5 10" "m50 50 10" "m50_every5 50 5")
[ -n "${VARIANTS:-}" ] && IFS=';' read -ra variants <<< "$VARIANTS"
for run in "$@"; do
  for variant in "${variants[@]}"; do
    read -r name multiplier every penalty <<< "$variant"
    copy=$out/$(basename "$run")_$name
    [ -f "$copy/adapt/validation/summary.json" ] && continue
    rm -rf "$copy" && mkdir -p "$copy"
    cp "$run/checkpoint.pt" "$run/config.yaml" "$run/metrics.jsonl" "$run/summary.json" \
      "$run/oracle.json" "$copy/"
    [ -d "$run/family" ] && cp -r "$run/family" "$copy/"
    sed -i -E "/^adapt:/,/^[a-z]/{s/^  lr_multiplier: .*/  lr_multiplier: $multiplier/;s/^  every: .*/  every: $every/}" "$copy/config.yaml"
    [ -n "$penalty" ] && sed -i -E "/^adapt:/,/^[a-z]/s/^  done_penalty: .*/  done_penalty: $penalty/" "$copy/config.yaml"
    grep -q "^  lr_multiplier: $multiplier$" "$copy/config.yaml"
    "$ghp" adapt --run-dir "$copy" --task validation --episodes 1 --threads 1 --quiet
  done
done
