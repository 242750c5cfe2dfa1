#!/bin/bash
# The cusum detector calibrated again under 50x every 5 steps: copies of the detector study's
# calibration fits that differ in adapt.lr_multiplier and adapt.every alone, each adapted on
# its training tasks with alarms off as docs/results/detector/run.sh does (3 episodes without a
# change; 2 with the goal moved to x = 0 at step 50 of the second), then the drift and
# threshold that docs/results/detector/analyze.py's rule picks from them.
#   docs/results/adapt_settings/calibrate.sh FITS OUT_DIR [SEED...]   (default seeds 300 301)
# FITS/seed<N> are the detector study's fits (with their checkpoints); OUT_DIR/seed<N> gets
# each copy. GHP_PYRO names the ghp-pyro command (default: the one on the PATH); an
# adaptation already finished is skipped.
set -euo pipefail
[[ $# -ge 2 ]] || { echo "usage: calibrate.sh FITS OUT_DIR [SEED...]" >&2; exit 2; }
fits=$1 out=$2; shift 2
seeds=("$@"); [[ ${#seeds[@]} -gt 0 ]] || seeds=(300 301)
ghp=${GHP_PYRO:-ghp-pyro}
off=(--detector cusum --change-threshold 1e9 --cusum-from-episode 1 --threads 1 --quiet)
for seed in "${seeds[@]}"; do
  copy=$out/seed$seed
  "$(dirname "$0")/copy_at.sh" "$fits/seed$seed" "$copy" 50 5
  # (a directory names the detector where it is not the config's default)
  compgen -G "$copy/adapt/train_factor*_threshold-1e+09_from-1/summary.json" > /dev/null ||
    "$ghp" adapt --run-dir "$copy" --task train --episodes 3 --on-change factor "${off[@]}"
  compgen -G "$copy/adapt/train_switch-2@50-goal_x-0.0_continue*_threshold-1e+09_from-1/summary.json" \
    > /dev/null ||
    "$ghp" adapt --run-dir "$copy" --task train --episodes 2 --switch 2@50:goal_x=0.0 \
      --on-change continue "${off[@]}"
done
python "$(dirname "$0")/../detector/analyze.py" "$out" --calibration "${seeds[@]}"
