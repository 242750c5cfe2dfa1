#!/bin/bash
# Side by side, one after another on the idle machine: old (de8432a, /work/baseline) vs new.
set -u
M=docs/results/throughput
OLD=/work/baseline/.venv/bin/ghp-pyro
NEW=/work/main/.venv/bin/ghp-pyro
log() { echo "$(date +%T) load $(cut -d' ' -f1-3 /proc/loadavg) $*" >> $M/times.log; }
t() { local name=$1; shift; log "start $name"; local s=$(date +%s.%N); "$@" > $M/$name.out 2>&1; local rc=$?; local e=$(date +%s.%N); echo "$name rc=$rc wall_s=$(echo "$e - $s" | bc)" >> $M/times.log; }
rm -rf $M/old_cp $M/new_cp $M/old_ant $M/new_ant $M/eval_old $M/eval_new
cd $M
t fit_old_cartpole $OLD fit --structure structured --run-dir $M/old_cp --quiet
t fit_new_cartpole $NEW fit --structure structured --run-dir $M/new_cp --quiet
cp -r $M/old_cp $M/eval_old; cp -r $M/old_cp $M/eval_new
rm -f $M/eval_old/oracle.json $M/eval_new/oracle.json
t evaluate_old $OLD evaluate --run-dir $M/eval_old --episodes 1 --quiet
t evaluate_new $NEW evaluate --run-dir $M/eval_new --episodes 1 --quiet
t fit_old_ant $OLD fit --env crippled-leg-direction-ant --structure structured --run-dir $M/old_ant --quiet
t fit_new_ant $NEW fit --env crippled-leg-direction-ant --structure structured --run-dir $M/new_ant --quiet
log done
