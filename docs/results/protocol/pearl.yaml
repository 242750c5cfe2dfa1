# The first protocol's PEARL and PEARL-N seeds on cartpole-swingup: `ghp-pyro pearl --config` over the
# cpu preset. Two changes, neither chosen on the cartpole's returns:
# - the original's 3 x 200 context encoder (oyster's), in place of the preset's 2 x 64: on the
#   point-navigation check the 2 x 64 encoder never learned to infer the goal, the 3 x 200 one
#   did (docs/RESULTS.md, "PEARL on point navigation");
# - 170 iterations: about 2,000 initial + 170 x 990 = 170,000 steps (episodes end early when
#   the cart leaves the track; the cpu-preset PEARL run averaged 986 steps an iteration), about
#   10.9x the protocol's structured fit (15,583 steps at seed 0), the issue's "at least 10x".
encoder_hidden: [200, 200, 200]
iterations: 170
