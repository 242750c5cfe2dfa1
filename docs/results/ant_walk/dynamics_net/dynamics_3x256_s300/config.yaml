kind: fit
env: crippled-leg-direction-ant
structure: structured
preset: cpu
seed: 300
split_seed: 0
device: cpu
threads: 2
structure_args: {}
true_reward: false
model:
  ensemble_size: 5
  dynamics_hidden:
  - 256
  - 256
  - 256
  reward_hidden:
  - 32
  latent_dim: 4
  guide_init_scale: 0.1
  heteroscedastic_reward: true
  reward_log_offset: null
train:
  steps: 1000
  batch_size: 256
  lr: 0.001
  weight_decay: 5.0e-05
  num_particles: 2
  specialist_steps: null
  holdout_fraction: 0.0
  eval_every: 100
  patience: 5
  fresh_start: false
planner:
  horizon: 10
  population: 100
  elite_fraction: 0.1
  iterations: 3
  alpha: 0.1
  smoothing: std
  particles: 10
  done_penalty: 0.0
  termination_rule: particle
  reward: mean
  latents: iteration
  init_std: 0.5
  sampling: clip
  warm_start: true
loop:
  random_episodes: 1
  rounds: 22
  episode_steps: 200
  train_tasks: null
adapt:
  every: 10
  iterations: 100
  lr_multiplier: 5.0
  episodes: 1
  eval_episodes: 1
  done_penalty: -100.0
  switches: []
  on_change: continue
  detector: cusum
  change_threshold: 5.0
  cusum_threshold: 750.0
  cusum_drift: 0.0
  cusum_from_episode: 2
