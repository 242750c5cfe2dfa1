#!/bin/bash
# The reward's log offset on the long pole: the structured model at the cpu preset on pilot
# seeds, 16 rounds, with model.reward_log_offset at 1e-12 (sSEED_r16_log12), to set beside the
# committed 16-round fits of the same seeds at the default 1e-6 (docs/results/long_fits/runs);
# then report.py. GHP_PYRO names the ghp-pyro command (default: the one on the PATH).
#   docs/results/reward_offset/run.sh RUNS_DIR [SEED...]   (default seeds 300 301)
# The runs ran in two queues side by side, --threads 1 each; the committed files are
# scripts/copy_run_files.sh RUNS_DIR docs/results/reward_offset/runs "s*".
set -euo pipefail
[[ $# -ge 1 ]] || { echo "usage: run.sh RUNS_DIR [SEED...]" >&2; exit 2; }
root=$1; shift
seeds=("$@"); [[ ${#seeds[@]} -gt 0 ]] || seeds=(300 301)
ghp=${GHP_PYRO:-ghp-pyro}
for seed in "${seeds[@]}"; do
  run=$root/s${seed}_r16_log12
  if [ -f "$run/checkpoint.pt" ] && [ ! -f "$run/summary.json" ]; then
    "$ghp" fit --resume --run-dir "$run" --threads 1 --quiet
  elif [ ! -f "$run/summary.json" ]; then
    "$ghp" fit --structure structured --preset cpu --seed "$seed" --set loop.rounds=16 \
      --set model.reward_log_offset=1e-12 --run-dir "$run" --threads 1 --quiet
  fi
done
python "$(dirname "$0")/report.py" "$(dirname "$0")/../long_fits/runs" "$root"
