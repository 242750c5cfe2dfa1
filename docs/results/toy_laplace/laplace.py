"""The toy's SVI posteriors against a Laplace approximation (``ghp-pyro toy``'s inference).

For a mean-field Gaussian guide on a near-Gaussian posterior, the optimum of the ELBO has the
posterior's mode as its mean and ``1 / sqrt(diag H)`` as its stds, ``H`` the Hessian of the
negative log joint at the mode (:func:`ghp_pyro.toy.laplace_approximation`: L-BFGS in float64,
autograd). The SVI posterior of :func:`ghp_pyro.toy.infer_episode` is compared with it:

1. on every episode of the default run (seed 0), by wrapping ``infer_episode``;
2. on six random episodes (both poles, env seeds 1 to 3) at 400 (the default), 1,000 and 3,000
   SVI steps.

Run from the repository root (about 7 minutes on one core)::

    python docs/results/toy_laplace/laplace.py

It writes ``laplace.json`` and prints the tables of ``docs/RESULTS.md``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pyro
import torch

from ghp_pyro import toy
from ghp_pyro.envs.cartpole import CartPoleSwingUpEnv
from ghp_pyro.episodes import play
from ghp_pyro.toy import control as toy_run

OUT = Path(__file__).with_name("laplace.json")
BUDGETS = (400, 1000, 3000)
ENV_SEEDS = (1, 2, 3)


def compare(q: toy.Belief, data: dict, prior: toy.Belief, cfg: toy.ToyConfig) -> dict:
    # started at the SVI posterior: the mode it should have found, not the mirrored goal
    laplace = toy.laplace_approximation(data, prior, cfg, q.loc)
    mode, std = laplace.loc, laplace.scale
    return {"mean_error_in_std": ((q.loc.double() - mode) / std).tolist(),
            "std_ratio": (q.scale.double() / std).tolist(), "laplace_std": std.tolist()}


def default_run() -> list[dict]:
    rows, inner = [], toy.infer_episode

    def checked(data, prior, cfg, prefix):
        q, loss = inner(data, prior, cfg, prefix)
        rows.append({"prefix": prefix, **compare(q, data, prior, cfg)})
        return q, loss

    # run_toy looks infer_episode up in its own module, so the wrapper goes there
    toy_run.infer_episode = checked
    try:
        result = toy.run_toy()
    finally:
        toy_run.infer_episode = inner
    per_task = len(rows) // len(result["tasks"])
    for i, row in enumerate(rows):
        row["pole_length"] = result["tasks"][i // per_task]["pole_length"]
        row["episode"] = i % per_task + 1
    return rows


def random_episodes() -> list[dict]:
    rows = []
    for length in (0.5, 0.7):
        env = CartPoleSwingUpEnv(pole_length=length, action_scale=1.0, goal_x=0.0,
                                 reward_mode="squared", track_limit=False)
        for seed in ENV_SEEDS:
            data = play(env, None, 200, seed).tensors()
            prior = toy.Belief.standard_normal()
            for steps in BUDGETS:
                cfg = toy.ToyConfig(svi_steps=steps)
                pyro.clear_param_store()
                pyro.set_rng_seed(0)
                start = time.perf_counter()
                q, _ = toy.infer_episode(data, prior, cfg, "laplace")
                rows.append({"pole_length": length, "env_seed": seed, "svi_steps": steps,
                             "svi_s": time.perf_counter() - start,
                             **compare(q, data, prior, cfg)})
    return rows


def worst(rows: list[dict]) -> tuple[float, float, float]:
    """Largest |mean error| (stds), and the smallest and largest std ratio."""
    err = max(abs(e) for r in rows for e in r["mean_error_in_std"])
    ratios = [x for r in rows for x in r["std_ratio"]]
    return err, min(ratios), max(ratios)


def main() -> None:
    torch.set_num_threads(1)
    result = {"default_run": default_run(), "random_episodes": random_episodes()}
    OUT.write_text(json.dumps(result, indent=1) + "\n")
    print("| | episodes | largest mean error (Laplace stds) | std ratio SVI / Laplace |")
    print("|---|---|---|---|")
    err, low, high = worst(result["default_run"])
    print(f"| default run, 400 steps | {len(result['default_run'])} | {err:.2f} | "
          f"{low:.2f} to {high:.2f} |")
    for steps in BUDGETS:
        rows = [r for r in result["random_episodes"] if r["svi_steps"] == steps]
        err, low, high = worst(rows)
        secs = sum(r["svi_s"] for r in rows) / len(rows)
        print(f"| random episodes, {steps} steps ({secs:.0f} s each) | {len(rows)} | {err:.2f} | "
              f"{low:.2f} to {high:.2f} |")


if __name__ == "__main__":
    main()
