#!/bin/bash
# Seeds 1-4 of the new cpu-preset structured fit (seed 0 is the timed run), two at a time, 1 thread each.
set -u
M=docs/results/throughput
NEW=/work/main/.venv/bin/ghp-pyro
for i in 1 2 3; do $NEW bench svi --env cartpole-swingup --hidden 64,64 --repeats 60 --json >> $M/svi.jsonl 2>/dev/null; done
$NEW bench svi --repeats 30 --json >> $M/svi_paper.jsonl 2>/dev/null
echo "$(date +%T) svi done" >> $M/seeds.log
for pair in "1 2" "3 4"; do
  for s in $pair; do
    rm -rf $M/seed$s
    $NEW fit --structure structured --seed $s --threads 1 --run-dir $M/seed$s --quiet > $M/seed$s.out 2>&1 &
  done
  wait
  echo "$(date +%T) done $pair" >> $M/seeds.log
done
