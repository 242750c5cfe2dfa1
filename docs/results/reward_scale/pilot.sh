#!/bin/bash
# The reward likelihood's pilot fits: the structured model at the cpu preset, today's Gaussian
# reward (base) and a log-scale one (log6cap: model.reward_log_offset = 1e-6, the planner's
# value capped at the largest reward seen), pilot seeds. The committed log6 runs ran at
# 45884bf, before the cap (82305dd); the same setting gives log6cap since.
#   docs/results/reward_scale/pilot.sh RUNS_DIR [SEED...]     (default seeds 300 301 302 303)
set -e
root=${1:?RUNS_DIR}; shift
for seed in ${@:-300 301 302 303}; do
  ghp-pyro fit --structure structured --preset cpu --seed $seed --run-dir $root/base_s$seed --quiet
  ghp-pyro fit --structure structured --preset cpu --seed $seed --run-dir $root/log6cap_s$seed --quiet \
    --set model.reward_log_offset=0.000001
done
python docs/results/reward_scale/pilot_report.py $root
