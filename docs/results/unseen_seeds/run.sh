#!/bin/bash
# The cpu defaults on seeds no choice looked at (200-204):
# - structured fits of 16 rounds on the training tasks, each fit's first validation episode at
#   5x every 10 steps and at 50x every 5 (docs/results/adapt_settings/sweep.sh: copies of the
#   run that differ in those settings alone);
# - the first 3 of them continued to 30 rounds in copies (sSEED_r30; a fit of R rounds plays
#   the first R rounds of a longer fit of the same seed exactly, tests/test_loop.py);
# - the joint model and the Generalist, 16 rounds, on the first 3 seeds;
# then the reports. GHP_PYRO names the ghp-pyro command (default: the one on the PATH); a fit
# or adaptation already finished is skipped, a fit begun is resumed.
#   docs/results/unseen_seeds/run.sh RUNS_DIR [SEED...]     (default seeds 200-204)
# RUNS_DIR/STRUCTURE/sSEED_rROUNDS gets each fit, RUNS_DIR/validation_settings the copies. The
# committed runs (without checkpoints or transitions: scripts/copy_run_files.sh) ran in two
# queues side by side, --threads 1 each: runs_1e-12 at the cpu default (the reward's log
# offset 1e-12), runs at the offset before (1e-6).
set -euo pipefail
[[ $# -ge 1 ]] || { echo "usage: run.sh RUNS_DIR [SEED...]" >&2; exit 2; }
root=$1; shift
seeds=("$@"); [[ ${#seeds[@]} -gt 0 ]] || seeds=(200 201 202 203 204)
ghp=${GHP_PYRO:-ghp-pyro}
here=$(dirname "$0")
fit() {  # fit STRUCTURE SEED
  local run=$root/$1/s${2}_r16
  [ -f "$run/summary.json" ] && return 0
  if [ -f "$run/checkpoint.pt" ]; then "$ghp" fit --resume --run-dir "$run" --threads 1 --quiet
  else "$ghp" fit --structure "$1" --preset cpu --seed "$2" --set loop.rounds=16 \
    --run-dir "$run" --threads 1 --quiet; fi
}
continue_to_30() {  # continue_to_30 SEED
  local src=$root/structured/s${1}_r16 dest=$root/structured/s${1}_r30
  [ -f "$dest/summary.json" ] && return 0
  [ -d "$dest" ] || { mkdir -p "$dest" && cp -r "$src"/{checkpoint.pt,metrics.jsonl,config.yaml,transitions} "$dest"/ &&
    sed -i -E "s/^  rounds: [0-9]+$/  rounds: 30/" "$dest/config.yaml"; }
  "$ghp" fit --resume --run-dir "$dest" --threads 1 --quiet
}
for seed in "${seeds[@]}"; do
  fit structured "$seed"
  GHP_PYRO=$ghp VARIANTS="m5 5 10;m50_every5 50 5" \
    bash "$here/../adapt_settings/sweep.sh" "$root/validation_settings" "$root/structured/s${seed}_r16"
done
for seed in "${seeds[@]:0:3}"; do
  continue_to_30 "$seed"
  fit joint "$seed"
  fit generalist "$seed"
done
python "$here/../long_fits/report.py" "$root/structured" --settings "$root/validation_settings"
python "$here/report.py" "$root"
