"""PEARL on 2-D point navigation, goals on a half circle: does the port solve a
family PEARL is known to solve?

    python docs/results/pearl_check/point_navigation.py [--iterations 150] [--seed 0] \
        [--hidden 128,128] [--batch-size 64] [--json out.json]

oyster's ``point-robot`` settings (:func:`~ghp_pyro.baselines.pearl.point_navigation.point_config`)
with smaller SAC nets and RL batches by default (2 x 128 policy, Q and V nets and 64 RL
transitions per task; oyster's 3 x 300 nets with 256 transitions cost about 0.6 s a gradient
step on a busy 2-core CPU, and 2 x 128 with 256 about 0.1 s), and oyster's encoder, 3 x 200
(a 2 x 64 encoder learned much more slowly: docs/RESULTS.md).
Every ``--eval-every`` iterations, PEARL's test protocol (one exploration episode with ``z``
from the prior, two with ``z`` from the posterior) on the 20 held-out goals and on 20 of the
training goals; prints and records the mean score (0: stay at the origin, 1: the best episode)
and final distance to the goal per test episode. With ``--json OUT``, the curve is written there
and the state (nets, optimizers, buffers) beside it as ``OUT`` with ``.pt`` after every
evaluation; the same command then goes on from there, to ``--iterations`` in all, as an
uninterrupted run would (every draw is seeded by the episode or iteration).
"""

import argparse
import json
import time
from pathlib import Path

import torch

from ghp_pyro.baselines.pearl.point_navigation import NUM_TRAIN, PointNavigationPearl, point_config
from ghp_pyro.checkpoint import load_checkpoint, save_checkpoint


def main(iterations: int, seed: int, hidden: tuple[int, ...], encoder_hidden: tuple[int, ...],
         batch_size: int, eval_every: int, out: str | None = None,
         observe_goal: bool = False) -> dict:
    cfg = point_config(seed=seed, hidden=hidden, encoder_hidden=encoder_hidden,
                       batch_size=batch_size)
    pearl = PointNavigationPearl(cfg, observe_goal)
    curve, start, first = [], time.perf_counter(), 0
    checkpoint = Path(out).with_suffix(".pt") if out else None
    if checkpoint and checkpoint.exists():  # go on from the last evaluation
        state = load_checkpoint(checkpoint)
        pearl.load_state_dict(state["pearl"])
        first, curve = state["iteration"], json.load(open(out))["curve"]
        start -= curve[-1]["wall_s"]
        print(f"resumed at iteration {first}", flush=True)
    result = {"seed": seed, "iterations": iterations, "observe_goal": observe_goal,
              "hidden": list(hidden),
              "encoder_hidden": list(encoder_hidden), "threads": torch.get_num_threads(),
              "config": {k: v for k, v in cfg.to_dict().items()
                         if k not in ("kind", "env", "tasks", "structure", "oracle_preset")},
              "curve": curve}
    for it in range(first, iterations):
        losses = pearl.iteration(it)
        if (it + 1) % eval_every == 0 or it + 1 == iterations:
            test = pearl.test_goals(pearl.goals[NUM_TRAIN:])
            train = pearl.test_goals(pearl.train_goals[:20], seed_offset=100)
            row = {"iteration": it + 1, "total_steps": pearl.total_steps,
                   "wall_s": round(time.perf_counter() - start, 1),
                   "train_return": round(losses["train_return"], 3),
                   "test": test, "train_goals": train}
            curve.append(row)
            print(f"iteration {it + 1} steps {pearl.total_steps}: test score per episode "
                  + " ".join(f"{s:.3f}" for s in test["score"]) + ", final distance "
                  + " ".join(f"{d:.3f}" for d in test["final_distance"])
                  + "; train goals " + " ".join(f"{s:.3f}" for s in train["score"]),
                  flush=True)
            if out:  # after every evaluation, so that a stopped run keeps its curve
                with open(out, "w") as f:
                    json.dump(result, f, indent=1)
                save_checkpoint(checkpoint, {"iteration": it + 1, "pearl": pearl.state_dict()})
    return result


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--iterations", type=int, default=150)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hidden", default="128,128")
    p.add_argument("--encoder-hidden", default="200,200,200")
    p.add_argument("--batch-size", type=int, default=64, help="RL transitions per task")
    p.add_argument("--eval-every", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--observe-goal", action="store_true",
                   help="diagnostic: the goal in the observation (SAC without inference)")
    p.add_argument("--json", default=None, help="write the result here")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    main(a.iterations, a.seed, tuple(int(x) for x in a.hidden.split(",")),
         tuple(int(x) for x in a.encoder_hidden.split(",")), a.batch_size, a.eval_every, a.json,
         a.observe_goal)
