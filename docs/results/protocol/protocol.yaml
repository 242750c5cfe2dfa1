# The first protocol's runs (docs/PROTOCOL.md): the cpu preset, with
env: cartpole-swingup
preset: cpu
model:
  reward_log_offset: null   # the Gaussian reward the cpu preset had when the protocol ran
loop:
  rounds: 16          # the budget rule on the pilot fits (docs/results/protocol/budget.py)
train:
  specialist_steps: 300   # per task model and round: twice the shared model's per transition
adapt:
  lr_multiplier: 50   # chosen on the validation split (docs/results/protocol/validation.py)
  every: 10           # the cpu preset's test-time settings when the protocol ran
  cusum_threshold: 750.0
  cusum_drift: 0.0
