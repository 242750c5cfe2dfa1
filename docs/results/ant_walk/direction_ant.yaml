# The ant-walk study's DirectionAnt runs: structured and Generalist x 3 seeds, two runs at a time with one
# thread each, sized so that the six fits and their evaluations take about 3 hours on 2 cores.
# The DirectionAnt pilot (docs/results/direction_ant_pilot, AMD EPYC) took 72-110 s per round of
# 7 x 200 steps with the other fit beside it, with no trend over its 8 rounds: 36 rounds are
# about 50 minutes a run, 3 pairs about 2.7 hours. 200-step episodes rather than the paper's
# 1,000: at the same compute, 36 rounds of model updates rather than 8, so that the forward
# progress has a trend per round to read. Everything else is the cpu preset.
env: direction-ant
preset: cpu
loop:
  rounds: 36
  episode_steps: 200
adapt:
  eval_episodes: 1    # the first-episode return on the held-out direction (NW)
