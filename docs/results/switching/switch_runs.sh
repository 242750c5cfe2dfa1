#!/bin/bash
# #26: switches in the second test episode at step 50 on the holdout tasks, continue vs factor
# usage: switch_runs.sh SEED   (the run in /work/measure/s15/seeds/seedSEED); runs already
# finished (a summary.json) are skipped
seed=$1; run=/work/measure/s15/seeds/seed$seed
log=/work/measure/s15/seeds/switch_seed$seed.log
for spec in "2@50:goal_x=-1.0 goal_x--1.0" "2@50:pole_length=0.5 pole_length-0.5"; do
  set -- $spec
  for mode in continue factor; do
    if [ -f "$run/adapt/holdout_switch-2@50-$2_$mode/summary.json" ]; then continue; fi
    echo "$(date +%T) seed $seed holdout $1 $mode" >> $log
    /work/main/.venv/bin/ghp-pyro adapt --run-dir $run --task holdout --episodes 2 --switch $1 --on-change $mode --threads 1 --quiet >> $log 2>&1
  done
done
echo "$(date +%T) done" >> $log
