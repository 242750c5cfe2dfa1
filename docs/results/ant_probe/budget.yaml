loop:
  rounds: 8
  episode_steps: 200
adapt:
  eval_episodes: 1
