#!/bin/bash
# The first protocol's pilot fits (structured, cartpole-swingup, 24 rounds), seeds as arguments, at once
for seed in "$@"; do
  /work/main/.venv/bin/ghp-pyro fit --config /work/main/docs/results/protocol/pilot.yaml \
    --structure structured --seed $seed --run-dir /work/measure/s16/pilot/seed$seed \
    --threads 1 --quiet > /work/measure/s16/pilot/seed$seed.log 2>&1 &
done
wait
