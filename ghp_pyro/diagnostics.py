"""What a fit's models learn, seen from data the run already has (no extra environment steps).

Two diagnostics model-based RL looks at first:

- **One-step error on unseen data**: every planned episode of a round is scored by the model
  that planned it, before any training has seen it (the next round trains on it):
  dynamics NLL and MSE per state dimension, reward NLL and MSE
  (:func:`~ghp_pyro.inference.one_step_errors`). Its trend over rounds says whether the models
  still learn from new data or have stopped.
- **Model optimism**: at each step the planner expects a return over its horizon ``H`` of the
  plan it chose (:attr:`~ghp_pyro.planning.CEMPlanner.predicted_returns`); the environment then
  gives the return of the next ``H`` steps the agent took. Their mean difference over an
  episode (:func:`model_optimism`) is what the planner's model promised and did not deliver:
  positive where the planner exploits the model's errors.

Both are keys of each planned episode's line in ``metrics.jsonl``
(:data:`EPISODE_KEYS`), and their means per round go into ``summary.json``
(:func:`round_diagnostics`).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence

import numpy as np

#: The keys of a planned episode's ``metrics.jsonl`` line that this module's diagnostics add:
#: key -> meaning.
EPISODE_KEYS = {
    "heldout_dynamics_nll": "the model that planned the episode, on its transitions (never "
                            "trained on): the state change's NLL, nats per transition",
    "heldout_dynamics_mse": "the same: the state change's MSE per state dimension (a list)",
    "heldout_reward_nll": "the same: the reward's NLL, nats per transition",
    "heldout_reward_mse": "the same: the reward's MSE",
    "predicted_return_h": "the planner's expected return over its horizon for the plan it "
                          "chose, mean over the episode's scored steps",
    "realized_return_h": "the return the env gave over the next H steps from those steps",
    "optimism": "predicted_return_h - realized_return_h (positive: the model promised more)",
}

#: The per-round means of :func:`round_diagnostics` (``mse`` per dimension averaged too).
ROUND_KEYS = ("heldout_dynamics_nll", "heldout_dynamics_mse", "heldout_reward_nll",
              "heldout_reward_mse", "optimism", "predicted_return_h", "realized_return_h")


def rounded_floats(value: float | list, digits: int = 5) -> float | list:
    """A float or list of floats to ``digits`` significant digits, for ``metrics.jsonl``."""
    if isinstance(value, list):
        return [rounded_floats(x, digits) for x in value]
    return float(f"{float(value):.{digits}g}")


def model_optimism(predicted: Sequence[float], rewards: Sequence[float], horizon: int,
                   terminated: bool) -> dict[str, float] | None:
    """The planner's promise against the environment's return over one episode.

    :param predicted: per step, the return over ``horizon`` steps the step's plan expected.
    :param rewards: the rewards of the episode's steps.
    :param terminated: whether the episode ended in a terminal state: then the steps whose
        horizon passes its end are scored too (nothing more comes), else only the steps with
        ``horizon`` steps still ahead of them (a time limit cuts the rest).
    :returns: ``predicted_return_h``, ``realized_return_h`` (means over the scored steps) and
        ``optimism`` (their difference); ``None`` where no step can be scored.
    """
    if len(predicted) != len(rewards):
        raise ValueError(f"{len(predicted)} predictions for {len(rewards)} steps")
    r = np.asarray(rewards, dtype=np.float64)
    cumulative = np.concatenate([[0.0], np.cumsum(r)])
    steps = len(r) if terminated else max(0, len(r) - horizon + 1)
    scored = [(p, cumulative[min(t + horizon, len(r))] - cumulative[t])
              for t, p in enumerate(predicted[:steps]) if math.isfinite(p)]
    if not scored:
        return None
    pred, real = (float(np.mean(x)) for x in zip(*scored))
    return {"predicted_return_h": round(pred, 4), "realized_return_h": round(real, 4),
            "optimism": round(pred - real, 4)}


def planned_rounds(lines: Sequence[dict]) -> dict[int, list[dict]]:
    """A fit's planned episodes (``lines``: its ``metrics.jsonl``) by round (from 0)."""
    by_round: dict[int, list[dict]] = defaultdict(list)
    for line in lines:
        if line.get("phase") == "train" and "round" in line:
            by_round[line["round"]].append(line)
    return by_round


def round_diagnostics(lines: Sequence[dict]) -> list[dict]:
    """Per round of a fit's planned episodes (``lines``: its ``metrics.jsonl``), the means
    over the round's tasks of each key of :data:`ROUND_KEYS` that the lines hold, with the
    round's mean oracle fraction where there is one."""
    by_round = planned_rounds(lines)
    rows = []
    for rnd in sorted(by_round):
        got = by_round[rnd]
        row: dict = {"round": rnd}
        fractions = [m["oracle_fraction"] for m in got if m.get("oracle_fraction") is not None]
        if fractions:
            row["oracle_fraction"] = round(float(np.mean(fractions)), 4)
        for key in ROUND_KEYS:
            values = [m[key] for m in got if m.get(key) is not None]
            if values:
                mean = np.mean(np.asarray(values, dtype=np.float64), axis=0)
                row[key] = mean.round(4).tolist() if np.ndim(mean) else round(float(mean), 4)
        rows.append(row)
    return rows
