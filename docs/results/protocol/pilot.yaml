# The first protocol's pilot: the cpu preset with three times its rounds, to see where the structured
# model's training curve flattens. Seeds 100-102 are not protocol seeds.
env: cartpole-swingup
preset: cpu
model:
  reward_log_offset: null   # the Gaussian reward the cpu preset had when the protocol ran
loop:
  rounds: 24
