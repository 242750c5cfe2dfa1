#!/bin/bash
# One cpu-preset round of the structured model (ghp_pyro.benchmarks.fit.bench_fit, what
# `ghp-pyro bench fit` runs) at each CHECKOUT, alternating, PASSES times, 2 threads, the cores
# otherwise idle; each round's JSON in OUT_DIR/<commit>_<pass>.json.
#   docs/results/cost_check/bench_round.sh OUT_DIR CHECKOUT...     (PASSES=2 by default)
# Each CHECKOUT is a worktree of its commit run with the python on the PATH (one venv for
# all). The package is called directly, not through the CLI, whose module (like
# ghp_pyro.models) resolves to the venv's own checkout whatever the worktree.
set -euo pipefail
[[ $# -ge 2 ]] || { echo "usage: bench_round.sh OUT_DIR CHECKOUT..." >&2; exit 2; }
mkdir -p "$1"; out=$(realpath "$1"); shift
for pass in $(seq "${PASSES:-2}"); do
  for checkout in "$@"; do
    checkout=$(realpath "$checkout")
    name=$(git -C "$checkout" rev-parse --short=7 HEAD)
    (cd "$checkout" && PYTHONPATH=$checkout python -c "
import json, torch, ghp_pyro
torch.set_num_threads(2)
from ghp_pyro.benchmarks.fit import bench_fit
r = bench_fit()
r['package'] = ghp_pyro.__file__
print(json.dumps(r))") > "$out/${name}_$pass.json"
    echo "$name $pass $(date -Is)" >> "$out/log.txt"
  done
done
