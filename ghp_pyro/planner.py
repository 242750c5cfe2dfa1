"""Temporary shim: the planner moved to :mod:`ghp_pyro.planning`; import from there."""

from ghp_pyro.planning import *  # noqa: F401,F403
