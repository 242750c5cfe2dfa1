#!/bin/bash
# bench fit, one round, HEAD (1383d68) and the working tree alternately, idle machine
for i in 1 2; do
  for side in head main; do
    echo "$(date +%T) load $(cut -d' ' -f1-3 /proc/loadavg) start $side $i"
    (cd /tmp && /work/$side/.venv/bin/ghp-pyro bench fit --threads 2 --json) > fit_${side}_$i.json 2> fit_${side}_$i.err
  done
done
echo done
