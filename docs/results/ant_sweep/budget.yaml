# The Ant seed sweep in docs/RESULTS.md: crippled-leg-direction-ant at its cpu preset (a smoke
# test of the method, not a reproduction), sized so that 4 structures x 3 seeds (fit +
# evaluation) run in about 90 minutes on 2 cores, two runs at a time. Against the preset: one
# evaluation episode per test task (the first-episode return that the weak and strong claims
# are about), and each of the Specialist's twelve per-task models trains 200 steps per round
# (2.4 times the shared model's steps per transition: 1,000 steps over all twelve tasks' data)
# instead of 1,000 each, which would make its runs about five times as long as the others.
train:
  specialist_steps: 200
adapt:
  eval_episodes: 1
