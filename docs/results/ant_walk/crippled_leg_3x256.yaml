# The crippled-leg ant at the paper's dynamics net: docs/results/ant_walk/crippled_leg.yaml (22
# rounds of 12 tasks x 200 steps, everything else the cpu preset) with the dynamics ensemble's
# members at 3 hidden layers of 256 instead of the cpu preset's 2 of 128. Chosen on pilot seed
# 300 (docs/RESULTS.md, "What holds it back"): nets of this size trained on that fit's data
# planned at +0.423 m/s, those of the preset's size at +0.175. A round cost 607-690 s in
# the pilot's first 7 rounds and 924-1,119 s in rounds 10-11 on an AMD EPYC with 2 threads and
# the cores otherwise idle (its planner does about 5x the 2x128's matmul work): 22 rounds are
# about 4 to 6 hours of both cores a seed.
env: crippled-leg-direction-ant
preset: cpu
model:
  dynamics_hidden: [256, 256, 256]
loop:
  rounds: 22
  episode_steps: 200
adapt:
  eval_episodes: 1    # the first-episode returns on weak and holdout
