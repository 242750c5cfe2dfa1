#!/bin/bash
# The first protocol: the adaptation step size on the validation split (docs/PROTOCOL.md):
# each pilot fit adapted on `validation`, one episode per task, at lr_multiplier 5 and 50
# (copies of the run directory that differ in that one setting; checkpoints are not copied
# back into docs/).
for seed in "$@"; do
  run=/work/measure/s16/pilot/seed$seed
  for m in 5 50; do
    copy=/work/measure/s16/validation/seed${seed}_m$m
    if [ -f $copy/adapt/validation/summary.json ]; then continue; fi
    mkdir -p /work/measure/s16/validation && rm -rf $copy && cp -r $run $copy
    sed -i "s/^  lr_multiplier: .*/  lr_multiplier: $m/" $copy/config.yaml
    /work/main/.venv/bin/ghp-pyro adapt --run-dir $copy --task validation --episodes 1 \
      --threads 1 --quiet > $copy.log 2>&1
  done
done
