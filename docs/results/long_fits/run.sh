#!/bin/bash
# The cpu default over 16 and 30 rounds: the structured model on cartpole-swingup at the `cpu`
# preset, fitted to 16 rounds (sSEED_r16), the first seed then continued to 30 rounds in a copy
# (sSEED_r30; a fit of R rounds plays the first R rounds of a longer fit of the same seed
# exactly, tests/test_loop.py), each adapted on `validation` for one episode per task; then
# the report. GHP_PYRO names the ghp-pyro command (default: the one on the PATH).
#   docs/results/long_fits/run.sh RUNS_DIR SEED...
# The committed runs (docs/results/long_fits/runs, without checkpoints or transitions) were
# continued in the same way from the reward study's 8-round `log6cap` pilot fits of their
# seeds, whose config is the cpu default's.
set -euo pipefail
[[ $# -ge 2 ]] || { echo "usage: run.sh RUNS_DIR SEED..." >&2; exit 2; }
root=$1; shift
ghp=${GHP_PYRO:-ghp-pyro}
continue_to() {  # continue_to SRC DEST ROUNDS
  [ -d "$2" ] || { mkdir -p "$2" && cp -r "$1"/{checkpoint.pt,metrics.jsonl,config.yaml,transitions} "$2"/ &&
    sed -i -E "s/^  rounds: [0-9]+$/  rounds: $3/" "$2/config.yaml"; }
  [ -f "$2/summary.json" ] || "$ghp" fit --resume --run-dir "$2" --threads 1 --quiet
}
for seed in "$@"; do
  run=$root/s${seed}_r16
  [ -f "$run/summary.json" ] || "$ghp" fit --structure structured --preset cpu --seed "$seed" \
    --set loop.rounds=16 --run-dir "$run" --threads 1 --quiet
done
continue_to "$root/s${1}_r16" "$root/s${1}_r30" 30
for run in "$root"/s*_r*; do
  [ -f "$run/adapt/validation/summary.json" ] ||
    "$ghp" adapt --run-dir "$run" --task validation --episodes 1 --threads 1 --quiet
done
python "$(dirname "$0")/report.py" "$root"
