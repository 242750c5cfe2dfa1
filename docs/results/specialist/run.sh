#!/bin/bash
# The Specialist's training, on pilot seeds: the cpu preset's Specialist (8 rounds, training
# tasks only) under each variant below, then the report. The rule, fixed before the runs: the
# variant with the highest mean over seeds of the mean oracle fraction of rounds 6-8 becomes
# the Specialist's cpu default; one within 0.02 of it that trains fewer steps is taken
# instead.
#   docs/results/specialist/run.sh RUNS_DIR [SEED...]   (default seeds 300 301)
# RUNS_DIR/VARIANT/sSEED gets each fit. GHP_PYRO names the ghp-pyro command (default: the one
# on the PATH); a fit finished is skipped, a fit begun is resumed. VARIANTS (default the three
# below) gives others, separated by ";", each "NAME [KEY=VALUE...]" (--set settings).
set -euo pipefail
[[ $# -ge 1 ]] || { echo "usage: run.sh RUNS_DIR [SEED...]" >&2; exit 2; }
root=$1; shift
seeds=("$@"); [[ ${#seeds[@]} -gt 0 ]] || seeds=(300 301)
ghp=${GHP_PYRO:-ghp-pyro}
variants=("steps300 train.specialist_steps=300" "steps1500" "heldout train.holdout_fraction=0.1")
[ -n "${VARIANTS:-}" ] && IFS=';' read -ra variants <<< "$VARIANTS"
for seed in "${seeds[@]}"; do
  for variant in "${variants[@]}"; do
    read -r name settings <<< "$variant"
    run=$root/$name/s$seed
    [ -f "$run/summary.json" ] && continue
    if [ -f "$run/checkpoint.pt" ]; then "$ghp" fit --resume --run-dir "$run" --threads 1 --quiet
    else
      sets=(); for s in $settings; do sets+=(--set "$s"); done
      "$ghp" fit --structure specialist --preset cpu --seed "$seed" "${sets[@]}" \
        --run-dir "$run" --threads 1 --quiet
    fi
  done
done
python "$(dirname "$0")/report.py" "$root"
