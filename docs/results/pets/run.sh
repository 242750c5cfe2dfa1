#!/bin/bash
# The Specialist against PETS from mbrl-lib's components: for each seed, the cpu preset's
# Specialist on the first TASKS training tasks (loop.train_tasks) with its learned reward and
# with the true reward, PETS (pets.py) on the same fit's tasks, start states and schedule,
# then the table (compare.py): the Specialist's mean over its last 3 planned episodes minus
# PETS's, per seed and with Student's t interval over the seeds.
#   docs/results/pets/run.sh RUNS_DIR [SEED...]   (default seeds 200 201 202)
# RUNS_DIR/specialist_REWARD/sSEED gets each fit, RUNS_DIR/pets_REWARD/sSEED its PETS
# (REWARD: learned, true). PETS reads the fit's config.yaml alone, so the two sides do not
# depend on each other's results. GHP_PYRO names the ghp-pyro command (default: the one on
# the PATH), MBRL_PYTHON the python of the venv with mbrl 0.2.0 (pets.py's docstring;
# default /work/mbrl-venv/bin/python), TASKS the training tasks both play (default 4: the
# Specialist's per-task models never see each other's data, so more tasks add time, not
# strength; a PETS round plans one task at a time), REWARDS the rewards to run (default
# "learned true"; one each in two shells shares two cores evenly). A finished fit or PETS
# run is skipped.
set -euo pipefail
[[ $# -ge 1 ]] || { echo "usage: run.sh RUNS_DIR [SEED...]" >&2; exit 2; }
root=$1; shift
seeds=("$@"); [[ ${#seeds[@]} -gt 0 ]] || seeds=(200 201 202)
ghp=${GHP_PYRO:-ghp-pyro}
mbrl_python=${MBRL_PYTHON:-/work/mbrl-venv/bin/python}
tasks=${TASKS:-4}
read -ra rewards <<< "${REWARDS:-learned true}"
here=$(dirname "$0")
for seed in "${seeds[@]}"; do
  for reward in "${rewards[@]}"; do
    fit=$root/specialist_$reward/s$seed pets=$root/pets_$reward/s$seed
    true_reward=false; [ "$reward" = true ] && true_reward=true
    if [ ! -f "$fit/summary.json" ]; then
      if [ -f "$fit/checkpoint.pt" ]; then "$ghp" fit --resume --run-dir "$fit" --threads 1 --quiet
      else "$ghp" fit --structure specialist --preset cpu --seed "$seed" \
        --set true_reward=$true_reward --set loop.train_tasks="$tasks" --run-dir "$fit" \
        --threads 1 --quiet; fi
    fi
    [ -f "$pets/summary.json" ] || "$mbrl_python" "$here/pets.py" "$fit" "$pets" \
      --tasks "$tasks" --quiet
  done
done
python "$here/compare.py" "$root"/pets_*/s*
