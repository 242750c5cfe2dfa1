"""How a run's files score and round its returns: the fraction of the oracle's return
(:func:`fraction`, meaningless below :data:`MIN_ORACLE_RETURN`), and the numbers as the
metrics and summaries hold them."""

from __future__ import annotations

import math

import numpy as np

#: An oracle return below this is an oracle that failed its task (CEM on the true model can
#: miss a swing-up: protocol seed 6's ``pole_length=0.9, action_scale=1.2, goal_x=1.0`` scored
#: 0.018 against 58 to 85 on its other tasks), and a return over it means nothing. In return
#: units, about 1% of a swung-up cartpole episode's (the one family with a known model).
MIN_ORACLE_RETURN = 1.0


def rounded(x: float | None, digits: int = 4) -> float | None:
    return None if x is None else round(x, digits)


def mean_or_none(xs: list) -> float | None:
    """The mean of the values that are not ``None``; ``None`` if there are none."""
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def fraction(ret: float, oracle: float | None) -> float | None:
    """``ret`` as a fraction of the oracle's return, where there is a meaningful one."""
    if oracle is None or not math.isfinite(ret) or abs(oracle) < MIN_ORACLE_RETURN:
        return None
    return ret / oracle
