#!/bin/bash
# Threads under load: a two-round cpu fit idle and beside two busy loops (new default policy),
# and the old policy (2 threads) on bench fit, idle and loaded, with a timeout.
set -u
M=docs/results/throughput
NEW=/work/main/.venv/bin/ghp-pyro
log() { echo "$(date +%T) load $(cut -d' ' -f1-3 /proc/loadavg) $*" >> $M/loaded.log; }
t() { local name=$1; shift; log "start $name"; local s=$(date +%s.%N); "$@" > $M/$name.out 2>&1; local rc=$?; local e=$(date +%s.%N); echo "$name rc=$rc wall_s=$(echo "$e - $s" | bc)" >> $M/loaded.log; }
printf "loop:\n  rounds: 2\n" > $M/two_rounds.yaml
rm -rf $M/two_idle $M/two_loaded
t two_rounds_idle $NEW fit --config $M/two_rounds.yaml --run-dir $M/two_idle --quiet
t bench_fit_2threads_idle $NEW bench fit --threads 2 --json
python3 -c "while True: pass" & B1=$!
python3 -c "while True: pass" & B2=$!
sleep 3
t two_rounds_loaded $NEW fit --config $M/two_rounds.yaml --run-dir $M/two_loaded --quiet
t bench_fit_2threads_loaded timeout 400 $NEW bench fit --threads 2 --json
kill $B1 $B2
log done
