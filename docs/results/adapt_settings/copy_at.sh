#!/bin/bash
# A copy of a fitted run that differs in adapt.lr_multiplier and adapt.every alone (its
# checkpoint, config and run files; no transitions), made in DEST.tmp and moved to DEST once
# its config says so; a DEST already there is kept.
#   docs/results/adapt_settings/copy_at.sh RUN DEST MULTIPLIER EVERY
set -euo pipefail
[[ $# -eq 4 ]] || { echo "usage: copy_at.sh RUN DEST MULTIPLIER EVERY" >&2; exit 2; }
run=$1 dest=$2 multiplier=$3 every=$4
[ -f "$dest/config.yaml" ] && exit 0
rm -rf "$dest.tmp" && mkdir -p "$dest.tmp"
cp "$run"/{checkpoint.pt,config.yaml,metrics.jsonl,summary.json,oracle.json} "$dest.tmp/"
sed -i -E "/^adapt:/,/^[a-z]/{s/^  lr_multiplier: .*/  lr_multiplier: $multiplier/;s/^  every: .*/  every: $every/}" \
  "$dest.tmp/config.yaml"
grep -q "^  lr_multiplier: $multiplier$" "$dest.tmp/config.yaml" &&
  grep -q "^  every: $every$" "$dest.tmp/config.yaml"
mv "$dest.tmp" "$dest"
