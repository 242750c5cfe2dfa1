#!/bin/bash
# The change-detector study: structured fits at the cpu preset; the cusum detector's drift and
# threshold calibrated on the training tasks of the CALIBRATION fits, then its false alarms on
# the validation tasks and goal switches on the weak and holdout splits of the EVALUATION fits,
# beside the nll detector on the same switches.
#   usage: docs/results/detector/run.sh RUNS "CALIBRATION SEEDS" "EVALUATION SEEDS"
#   e.g.   docs/results/detector/run.sh RUNS "300 301" "0 302 1 2 3"   (log_reward_runs/)
# runs/ is the study of seeds "0 1" and "2 3 4" at 432dd25, whose cpu preset had a Gaussian
# reward.
# Writes RUNS/seed<N>, fitting the seeds that have no fit there (run from the repo root); then
# scripts/copy_run_files.sh RUNS OUT "seed*". The runs here ran in two queues side by side,
# --threads 1 each.
set -euo pipefail
runs=$1 calibration=$2 evaluation=$3
for seed in $calibration $evaluation; do
  [ -f $runs/seed$seed/summary.json ] || ghp-pyro fit --structure structured --preset cpu \
    --seed $seed --run-dir $runs/seed$seed --quiet
done
[ -f $runs/seed0/summary.json ] && ghp-pyro adapt --run-dir $runs/seed0 --task holdout --quiet  # the README's main job
# Calibration: alarms off (threshold 1e9), so every look's sum is recorded; the detector
# looks from the first episode (what analyze.py recomputes from)
for seed in $calibration; do
  ghp-pyro adapt --run-dir $runs/seed$seed --task train --episodes 3 --on-change factor \
    --detector cusum --change-threshold 1e9 --cusum-from-episode 1 --quiet
  ghp-pyro adapt --run-dir $runs/seed$seed --task train --episodes 2 \
    --switch 2@50:goal_x=0.0 --on-change continue --detector cusum --change-threshold 1e9 \
    --cusum-from-episode 1 --quiet
done
read drift threshold < <(python docs/results/detector/analyze.py $runs --calibration $calibration \
  --threshold-only)
cusum="cusum --change-threshold $threshold --cusum-drift $drift"
for seed in $evaluation; do
  ghp-pyro adapt --run-dir $runs/seed$seed --task validation --episodes 5 \
    --on-change factor --detector $cusum --quiet
  for detector in "$cusum" nll; do
    for switch in weak:0.0 weak:-1.0 holdout:-1.0; do
      ghp-pyro adapt --run-dir $runs/seed$seed --task ${switch%%:*} --episodes 2 \
        --switch 2@50:goal_x=${switch#*:} --on-change factor --detector $detector --quiet
    done
  done
done
python docs/results/detector/analyze.py $runs --calibration $calibration --evaluation $evaluation
