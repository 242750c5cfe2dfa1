#!/bin/bash
# The cusum detector at 50x every 5 steps on the unseen seeds' fits, with the drift (20 nats per
# transition) and threshold (200 nats) calibrated under those settings
# (docs/results/adapt_settings/calibrate.sh): in copies of each 16-round structured fit that
# differ in adapt.lr_multiplier and adapt.every alone, its false alarms on the validation split
# (5 episodes, nothing changed) and, where SWITCHES=1, its goal switches on the weak and holdout
# splits, as docs/results/detector/run.sh adapts them; then docs/results/detector/analyze.py.
#   docs/results/unseen_seeds/detector.sh FITS OUT_DIR SEED...
# FITS/sSEED_r16 are the fits (with their checkpoints: run.sh's RUNS_DIR/structured), OUT_DIR
# gets seedSEED for each copy and links to the calibration fits (seed300, seed301). GHP_PYRO
# names the ghp-pyro command (default: the one on the PATH); an adaptation already finished is
# skipped, so the script resumes.
set -euo pipefail
[[ $# -ge 3 ]] || { echo "usage: detector.sh FITS OUT_DIR SEED..." >&2; exit 2; }
fits=$1 out=$2; shift 2
ghp=${GHP_PYRO:-ghp-pyro}
here=$(cd "$(dirname "$0")" && pwd)
cusum=(--detector cusum --change-threshold 200 --cusum-drift 20)
mkdir -p "$out"
for seed in 300 301; do
  [ -e "$out/seed$seed" ] || ln -s "$here/../adapt_settings/calibration/seed$seed" "$out/seed$seed"
done
for seed in "$@"; do
  copy=$out/seed$seed
  "$here/../adapt_settings/copy_at.sh" "$fits/s${seed}_r16" "$copy" 50 5
  compgen -G "$copy/adapt/validation_factor*/summary.json" > /dev/null ||
    "$ghp" adapt --run-dir "$copy" --task validation --episodes 5 --on-change factor \
      "${cusum[@]}" --threads 1 --quiet
  [ "${SWITCHES:-0}" = 1 ] || continue
  for switch in weak:0.0 weak:-1.0 holdout:-1.0; do
    compgen -G "$copy/adapt/${switch%%:*}_switch-2@50-goal_x-${switch#*:}_factor*/summary.json" \
      > /dev/null ||
      "$ghp" adapt --run-dir "$copy" --task "${switch%%:*}" --episodes 2 \
        --switch "2@50:goal_x=${switch#*:}" --on-change factor "${cusum[@]}" --threads 1 --quiet
  done
done
python "$here/../detector/analyze.py" "$out" --calibration 300 301 --evaluation "$@" \
  --threshold 200 --drift 20
