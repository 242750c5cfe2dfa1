#!/bin/bash
# #26: the change detector's scores on the TRAINING tasks (fresh test latents, as at test),
# with a goal and a pole-length switch in the second episode and detection off (threshold
# 1e9: every round scored against all data so far). Seeds as arguments.
for seed in "$@"; do
  run=/work/measure/s15/seeds/seed$seed; log=/work/measure/s16/calibrate_seed$seed.log
  for switch in "2@50:goal_x=1.0" "2@50:pole_length=0.5"; do
    echo "$(date +%T) seed $seed train $switch" >> $log
    /work/main/.venv/bin/ghp-pyro adapt --run-dir $run --task train --episodes 2 \
      --switch $switch --on-change continue --change-threshold 1e9 --threads 1 --quiet >> $log 2>&1
  done
done
