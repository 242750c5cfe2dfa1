# The ant-walk study's crippled-leg-direction-ant runs: structured and Generalist x 3 seeds, two runs at
# a time with one thread each, sized so that the six fits and their evaluations take about 3
# hours on 2 cores. A round here is 12 tasks x 200 steps; on the AMD EPYC its planning step for
# 12 tasks in lockstep took 496 ms and its 1,000 SVI steps 25.6 s (docs/BENCHMARKS.md, idle, 2
# threads), so a round is about 125 s, more with one thread and a fit beside it: 22 rounds are
# about 50-55 minutes a run. 200-step episodes as for DirectionAnt (docs/results/ant_walk/
# direction_ant.yaml). Everything else is the cpu preset.
env: crippled-leg-direction-ant
preset: cpu
loop:
  rounds: 22
  episode_steps: 200
adapt:
  eval_episodes: 1    # the first-episode returns on weak and holdout
