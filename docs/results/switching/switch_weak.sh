#!/bin/bash
# #26 on the weak split: seeds given as arguments, one after another
for seed in "$@"; do
  run=/work/measure/s15/seeds/seed$seed; log=/work/measure/s15/seeds/switch_weak_seed$seed.log
  for spec in "2@50:goal_x=0.0 goal_x-0.0" "2@50:pole_length=0.9 pole_length-0.9"; do
    set -- $spec
    for mode in continue factor; do
      if [ -f "$run/adapt/weak_switch-2@50-$2_$mode/summary.json" ]; then continue; fi
      echo "$(date +%T) seed $seed weak $1 $mode" >> $log
      /work/main/.venv/bin/ghp-pyro adapt --run-dir $run --task weak --episodes 2 --switch $1 --on-change $mode --threads 1 --quiet >> $log 2>&1
    done
  done
done
