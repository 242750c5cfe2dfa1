# The reduced budget of the cartpole seed sweep in docs/RESULTS.md: the cpu preset cut so that
# 4 structures x 3 seeds (fit + evaluation) fit in about 2 hours on 2 cores, two runs at a time.
# Against the cpu preset: 6 rounds (not 8), 1000 SVI steps per round (not 1500) at lr 3e-3
# (not 1e-3; the dynamics net underfits at 1e-3), 2 CEM iterations (not 3), one evaluation
# episode per task (the first-episode return the claims are about) with 50 SVI iterations
# per adaptation round (not 100). Each of the Specialist's ten per-task models trains 200 steps
# per round: twice the steps per transition of the shared model (an epoch-matched budget
# would be 100), at twice its total cost.
loop:
  rounds: 6
train:
  steps: 1000
  lr: 0.003
  specialist_steps: 200
planner:
  iterations: 2
adapt:
  iterations: 50
  eval_episodes: 1
