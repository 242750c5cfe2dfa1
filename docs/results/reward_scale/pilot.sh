#!/bin/bash
# The reward likelihood's pilot fits: the structured model at the cpu preset, today's Gaussian
# reward (base) and a log-scale one (log6: model.reward_log_offset = 1e-6), pilot seeds. The
# committed log6 runs ran at 45884bf, before the planner's cap on a log-scale reward; from
# 82305dd on, log6 is the capped one (the committed log6cap_s300).
#   docs/results/reward_scale/pilot.sh RUNS_DIR [SEED...]     (default seeds 300 301)
set -e
root=${1:?RUNS_DIR}; shift
for seed in ${@:-300 301}; do
  ghp-pyro fit --structure structured --preset cpu --seed $seed --run-dir $root/base_s$seed --quiet
  ghp-pyro fit --structure structured --preset cpu --seed $seed --run-dir $root/log6_s$seed --quiet \
    --set model.reward_log_offset=0.000001
done
python docs/results/reward_scale/pilot_report.py $root
