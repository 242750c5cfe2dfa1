#!/bin/bash
# The change-detector study: 5 structured fits at the cpu preset; the cusum detector's drift
# and threshold calibrated on the training tasks of seeds 0-1, then its false alarms on the
# validation tasks and goal switches on the weak and holdout splits of seeds 2-4, beside the
# nll detector on the same switches.
#   usage: docs/results/detector/run.sh RUNS     (writes RUNS/seed<N>; run from the repo root)
# Here the same commands ran in two lanes side by side, --threads 1 each; then copy_runs.sh.
set -euo pipefail
runs=$1
for seed in 0 1 2 3 4; do
  ghp-pyro fit --structure structured --preset cpu --seed $seed --run-dir $runs/seed$seed --quiet
done
ghp-pyro adapt --run-dir $runs/seed0 --task holdout --quiet  # the README's main job
# Calibration: alarms off (threshold 1e9), so every look's sum is recorded; the detector
# looks from the first episode (what analyze.py recomputes from)
for seed in 0 1; do
  ghp-pyro adapt --run-dir $runs/seed$seed --task train --episodes 3 --on-change factor \
    --detector cusum --change-threshold 1e9 --cusum-from-episode 1 --quiet
  ghp-pyro adapt --run-dir $runs/seed$seed --task train --episodes 2 \
    --switch 2@50:goal_x=0.0 --on-change continue --detector cusum --change-threshold 1e9 \
    --cusum-from-episode 1 --quiet
done
read drift threshold < <(python docs/results/detector/analyze.py $runs --calibration 0 1 \
  --threshold-only)
cusum="cusum --change-threshold $threshold --cusum-drift $drift"
for seed in 2 3 4; do
  ghp-pyro adapt --run-dir $runs/seed$seed --task validation --episodes 5 \
    --on-change factor --detector $cusum --quiet
  for detector in "$cusum" nll; do
    for switch in weak:0.0 weak:-1.0 holdout:-1.0; do
      ghp-pyro adapt --run-dir $runs/seed$seed --task ${switch%%:*} --episodes 2 \
        --switch 2@50:goal_x=${switch#*:} --on-change factor --detector $detector --quiet
    done
  done
done
python docs/results/detector/analyze.py $runs --calibration 0 1 --evaluation 2 3 4
