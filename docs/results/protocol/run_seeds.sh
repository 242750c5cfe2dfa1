#!/bin/bash
# The protocol's fits, seed by seed (docs/PROTOCOL.md): run_seeds.sh SEED [SEED ...]
# Run from a checkout of the protocol's code commit (every run records its commit and CPU);
# all four structures of a seed finish before the next seed starts. Resumable: run it again.
set -u
cd "$(dirname "$0")/../../.."
for seed in "$@"; do
  echo "seed $seed start $(date -u +%FT%T)"
  .venv/bin/ghp-pyro sweep --config docs/results/protocol/protocol.yaml \
    --structures joint,structured,generalist,specialist --seeds "$seed" \
    --root docs/results/protocol/runs --num-cpus 2 --threads-per-run 1
  rc=$?
  echo "seed $seed end $(date -u +%FT%T) rc $rc"
done
