#!/bin/bash
# #26: the same switches with --on-change reset (every test latent back to the prior on a
# detected change), both splits; seeds as arguments, one after another
for seed in "$@"; do
  run=/work/measure/s15/seeds/seed$seed; log=/work/measure/s16/switch_reset_seed$seed.log
  for spec in "holdout 2@50:goal_x=-1.0" "holdout 2@50:pole_length=0.5" \
              "weak 2@50:goal_x=0.0" "weak 2@50:pole_length=0.9"; do
    set -- $spec
    name="$1_switch-$(echo $2 | sed 's/:/-/; s/=/-/')_reset"
    if [ -f "$run/adapt/$name/summary.json" ]; then continue; fi
    echo "$(date +%T) seed $seed $1 $2 reset" >> $log
    /work/main/.venv/bin/ghp-pyro adapt --run-dir $run --task $1 --episodes 2 --switch $2 \
      --on-change reset --threads 1 --quiet >> $log 2>&1
  done
done
