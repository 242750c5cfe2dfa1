#!/bin/bash
# Continue a finished run from its checkpoint to more rounds, then evaluate it, in a new
# directory (the original is untouched):
#   scripts/extend_fit.sh RUN_DIR NEW_RUN_DIR ROUNDS
# RUN_DIR: a fitted run (with its checkpoint.pt); NEW_RUN_DIR: a directory that does not exist
# yet; ROUNDS: the loop rounds the new run ends with. GHP_PYRO names the ghp-pyro command to run
# (default: ghp-pyro on the PATH). -h or --help prints the usage line. Exit 2, with one line on
# stderr, for bad arguments, a RUN_DIR without a checkpoint or a NEW_RUN_DIR that exists (nothing
# is written or overwritten then); a failed fit or evaluation exits with ghp-pyro's status.
# A fit of R rounds plays the first rounds of a fit of more rounds exactly (the schedule only
# appends rounds), and a resumed fit draws what an uninterrupted one draws, so NEW_RUN_DIR ends
# as the ROUNDS-round fit of the same seed would. Its own fit and evaluation are rewritten, so
# the copy leaves out summary.json, evaluation.json and adapt/.
#
# Run on the ant-walk study's three crippled-leg structured runs, to 30 rounds (8 more: what their
# 3-seed second-half slope, +0.007 m/s per round, says reaching 0.25 m/s takes from +0.190), with
# the test fixed before any of the new rounds was read: the walking rule of
# scripts/reward_parts.py on the 30-round runs (last-3-round speed >= 0.25 m/s, the lower end of
# its 95% t-interval over the 3 seeds above the random episodes' speed). The Generalists are not
# extended: no trend to test.
set -euo pipefail
usage="usage: extend_fit.sh RUN_DIR NEW_RUN_DIR ROUNDS"
[[ $# -eq 1 && ($1 == -h || $1 == --help) ]] && { echo "$usage"; exit 0; }
[[ $# -eq 3 && $3 =~ ^[0-9]+$ ]] || { echo "$usage" >&2; exit 2; }
src=$1 dest=$2 rounds=$3
ghp=${GHP_PYRO:-ghp-pyro}
[ -f "$src/checkpoint.pt" ] || { echo "extend_fit.sh: $src holds no checkpoint" >&2; exit 2; }
[ -e "$dest" ] && { echo "extend_fit.sh: $dest exists; give a new directory" >&2; exit 2; }
mkdir -p "$dest"
cp -r "$src/checkpoint.pt" "$src/metrics.jsonl" "$src/config.yaml" "$src/transitions" "$dest/"
sed -i -E "s/^  rounds: [0-9]+$/  rounds: $rounds/" "$dest/config.yaml"
grep -q "^  rounds: $rounds$" "$dest/config.yaml" || { echo "extend_fit.sh: no loop rounds in $dest/config.yaml" >&2; exit 2; }
"$ghp" fit --resume --run-dir "$dest" --threads 1 --quiet
"$ghp" evaluate --run-dir "$dest" --threads 1 --quiet
