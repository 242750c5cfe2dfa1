"""Benchmarks, run by ``ghp-pyro bench`` (measured numbers in docs/BENCHMARKS.md).

:mod:`~ghp_pyro.benchmarks.fit` times one round of a fit by its parts (training, planning,
env steps); :mod:`~ghp_pyro.benchmarks.planner` the planner's CEM / TS-infinity step against
the straightforward implementation and the roofline; :mod:`~ghp_pyro.benchmarks.mbrl` our
planner against mbrl-lib's PETS agent (where mbrl-lib is installed);
:mod:`~ghp_pyro.benchmarks.svi` one SVI step of the structured model against a hand-written
torch step; :mod:`~ghp_pyro.benchmarks.storage` the bytes and seconds of saving a fit's replay
buffer over a paper-scale run.
"""
