#!/bin/bash
# The example family from a file: the structured model and the Generalist on
# docs/families/pendulum.py at the cpu preset, 3 seeds, each adapted on the holdout; then the
# run files (no checkpoints, no transitions) copied into docs/results/pendulum/runs/.
#   usage: docs/results/pendulum/run.sh RUNS     (run from the repository root)
# Here the runs went in two lanes side by side, --threads 1 each.
set -euo pipefail
runs=$1
for seed in 0 1 2; do
  for structure in structured generalist; do
    run=$runs/${structure}_seed$seed
    ghp-pyro fit --env docs/families/pendulum.py --structure $structure --preset cpu \
      --seed $seed --run-dir "$run" --quiet
    ghp-pyro adapt --run-dir "$run" --task holdout --quiet
  done
done
here=$(dirname "$0")
for run in "$runs"/*_seed*; do
  out=$here/runs/$(basename "$run")
  mkdir -p "$out/adapt/holdout" "$out/family"
  cp "$run"/{config.yaml,summary.json,metrics.jsonl} "$out"/
  cp "$run"/family/* "$out/family/"
  cp "$run"/adapt/holdout/{summary.json,metrics.jsonl} "$out/adapt/holdout/"
done
python "$here/report.py" "$here/runs"
