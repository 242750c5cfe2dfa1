# Issue #27's pilot: the cpu preset with three times its rounds, to see where the structured
# model's training curve flattens. Seeds 100-102 are not protocol seeds.
env: cartpole-swingup
preset: cpu
loop:
  rounds: 24
