# The first protocol's reward-learning decomposition: the protocol's runs, planning on the true reward
env: cartpole-swingup
preset: cpu
model:
  reward_log_offset: null   # the Gaussian reward the cpu preset had when the protocol ran
true_reward: true
loop:
  rounds: 16
train:
  specialist_steps: 300
adapt:
  lr_multiplier: 50
