#!/bin/bash
# Issue #29's test of its own extrapolation: continue a finished run from its checkpoint
# to more rounds, then evaluate it, in a new directory (the original is untouched):
#   extend.sh RUN_DIR NEW_RUN_DIR ROUNDS
# A fit of R rounds plays the first rounds of a fit of more rounds exactly (the schedule only
# appends rounds), and a resumed fit draws what an uninterrupted one draws, so NEW_RUN_DIR ends
# as the ROUNDS-round fit of the same seed would. Its own fit and evaluation are rewritten, so
# the copy leaves out summary.json, evaluation.json and adapt/.
#
# Run in session 26 on the three structured runs, to 30 rounds (8 more: what their 3-seed
# second-half slope, +0.007 m/s per round, says reaching 0.25 m/s takes from +0.190), with the
# test fixed before any of the new rounds was read: the walking rule of reward_parts.py on the
# 30-round runs (last-3-round speed >= 0.25 m/s, the lower end of its 95% t-interval over the
# 3 seeds above the random episodes' speed). The Generalists are not extended: no trend to test.
set -euo pipefail
[[ $# -eq 3 && $3 =~ ^[0-9]+$ ]] || { echo "usage: extend.sh RUN_DIR NEW_RUN_DIR ROUNDS" >&2; exit 2; }
src=$1 dest=$2 rounds=$3
ghp=${GHP_PYRO:-ghp-pyro}
[ -f "$src/checkpoint.pt" ] || { echo "extend.sh: $src holds no checkpoint" >&2; exit 2; }
[ -e "$dest" ] && { echo "extend.sh: $dest exists; give a new directory" >&2; exit 2; }
mkdir -p "$dest"
cp -r "$src/checkpoint.pt" "$src/metrics.jsonl" "$src/config.yaml" "$src/transitions" "$dest/"
sed -i -E "s/^  rounds: [0-9]+$/  rounds: $rounds/" "$dest/config.yaml"
grep -q "^  rounds: $rounds$" "$dest/config.yaml" || { echo "extend.sh: no loop rounds in $dest/config.yaml" >&2; exit 2; }
"$ghp" fit --resume --run-dir "$dest" --threads 1 --quiet
"$ghp" evaluate --run-dir "$dest" --threads 1 --quiet
