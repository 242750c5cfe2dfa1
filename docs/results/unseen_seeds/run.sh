#!/bin/bash
# The cpu defaults on seeds no choice looked at (200-204): structured fits of 16 rounds on the
# training tasks, each fit's first validation episode at the preset's 5x every 10 steps and at
# 50x every 5 (docs/results/adapt_settings/sweep.sh, copies of the run that differ in those
# settings alone), then the report. GHP_PYRO names the ghp-pyro command (default: the one on
# the PATH); a fit or adaptation already finished is skipped, a fit begun is resumed.
#   docs/results/unseen_seeds/run.sh RUNS_DIR [SEED...]     (default seeds 200-204)
# RUNS_DIR/structured/sSEED_r16 gets each fit, RUNS_DIR/validation_settings the copies. The
# committed runs (docs/results/unseen_seeds/runs, without checkpoints or transitions:
# scripts/copy_run_files.sh) ran in two queues side by side, --threads 1 each.
set -euo pipefail
[[ $# -ge 1 ]] || { echo "usage: run.sh RUNS_DIR [SEED...]" >&2; exit 2; }
root=$1; shift
seeds=("$@"); [[ ${#seeds[@]} -gt 0 ]] || seeds=(200 201 202 203 204)
ghp=${GHP_PYRO:-ghp-pyro}
here=$(dirname "$0")
for seed in "${seeds[@]}"; do
  run=$root/structured/s${seed}_r16
  if [ ! -f "$run/summary.json" ]; then
    if [ -f "$run/checkpoint.pt" ]; then "$ghp" fit --resume --run-dir "$run" --threads 1 --quiet
    else "$ghp" fit --structure structured --preset cpu --seed "$seed" --set loop.rounds=16 \
      --run-dir "$run" --threads 1 --quiet; fi
  fi
  GHP_PYRO=$ghp VARIANTS="m5 5 10;m50_every5 50 5" \
    bash "$here/../adapt_settings/sweep.sh" "$root/validation_settings" "$run"
done
python "$here/../long_fits/report.py" "$root/structured" --settings "$root/validation_settings"
