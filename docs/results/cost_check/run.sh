#!/bin/bash
# The cost check: the README's fit (cpu preset, structured, seed 0, 8 rounds, 2 threads) at two
# or more commits, one after the other, the cores otherwise idle; each fit's wall time, as the
# shell measured it, appended to OUT_DIR/times.txt.
#   docs/results/cost_check/run.sh OUT_DIR CHECKOUT...
# Each CHECKOUT is a worktree of its commit (git worktree add DIR COMMIT), run with the python
# on the PATH (one venv for all); OUT_DIR/at_<commit> gets its run.
set -euo pipefail
[[ $# -ge 2 ]] || { echo "usage: run.sh OUT_DIR CHECKOUT..." >&2; exit 2; }
mkdir -p "$1"; out=$(realpath "$1"); shift
for checkout in "$@"; do
  checkout=$(realpath "$checkout")
  name=at_$(git -C "$checkout" rev-parse --short=7 HEAD)
  rm -rf "${out:?}/$name"
  start=$(date +%s.%N)
  (cd "$checkout" && PYTHONPATH=$checkout python -c "from ghp_pyro.cli.main import main; main()" \
    fit --structure structured --preset cpu --seed 0 --run-dir "$out/$name" --threads 2 --quiet)
  echo "$name $(python -c "print(round($(date +%s.%N) - $start, 1))") s $(date -Is)" >> "$out/times.txt"
done
