# Issue #28's PEARL and PEARL-N seeds on cartpole-swingup: `ghp-pyro pearl --config` over the
# cpu preset. Two changes, neither chosen on the cartpole's returns:
# - the original's 3 x 200 context encoder (oyster's), in place of the preset's 2 x 64: on the
#   point-navigation check the 2 x 64 encoder never learned to infer the goal, the 3 x 200 one
#   did (docs/RESULTS.md, "PEARL on point navigation");
# - 160 iterations: 2,400 initial + 160 x 1,000 steps = 162,400 steps, 10.4x the protocol's
#   structured fit (15,583 steps at seed 0), the issue's "at least 10x".
encoder_hidden: [200, 200, 200]
iterations: 160
