# Issue #27's reward-learning decomposition: the protocol's runs, planning on the true reward
env: cartpole-swingup
preset: cpu
true_reward: true
loop:
  rounds: 16
train:
  specialist_steps: 300
adapt:
  lr_multiplier: 50
