"""How many SVI steps a round: the held-out error as one round's training goes on, warm and
fresh.

    python docs/results/training_length/offline.py RUN_DIR... [--warm 3000] [--fresh 4500]
        [--every 250] [--out FILE.json]

For each finished fit whose checkpoint and transitions are kept: the data its last round
trained on, and the run's last episodes (one per training task, planned after that training
and never trained on) held out, as mbrl-lib's ``ModelTrainer`` holds out a validation part.

- **warm**: the run's final nets, guide and optimizer state, trained ``--warm`` steps more on
  the same data, as a next round would be (step 0 is where the run's last round, ``train.steps``
  long, ended);
- **fresh**: nets and guide from the run's initial weights (its ``init`` seed), trained from
  scratch on the same data for ``--fresh`` steps.

Every ``--every`` steps: the held-out one-step errors (:func:`ghp_pyro.inference.
one_step_errors`: dynamics and reward NLL and MSE, the dynamics MSE averaged over the state's
dimensions, the latents at the guide's means) and two
rank correlations of the reward the planner uses (the median) with the true one: on the
transitions far from the goal (true ``r < 0.01``) and on sums over windows of the planner's
horizon. Training tasks only.
"""

from __future__ import annotations

import argparse
import json
import math

import pyro
import torch

from ghp_pyro.adaptation import FittedRun
from ghp_pyro.buffer import EpisodeStore, ReplayBuffer
from ghp_pyro.checkpoint import load_checkpoint
from ghp_pyro.episodes import reseed, seed_for
from ghp_pyro.inference import Trainer, one_step_errors, transition_trace
from ghp_pyro.learners import make_learner
from ghp_pyro.run_dir import own_structure


def spearman(a: torch.Tensor, b: torch.Tensor) -> float:
    ra, rb = a.argsort().argsort().double(), b.argsort().argsort().double()
    ra, rb = ra - ra.mean(), rb - rb.mean()
    return float((ra * rb).sum() / (ra.norm() * rb.norm()))


def split(run: FittedRun) -> tuple[ReplayBuffer, list[ReplayBuffer]]:
    """The data the last round trained on, and the episodes after it (one buffer each)."""
    state = load_checkpoint(run.rd.checkpoint)
    tasks = [run.family.parse_task(s) for s in state["buffer"]["tasks"]]
    files = state["buffer"]["episode_files"]
    cut = files[-1]["episode"] - len(run.learner.tasks) + 1
    store = EpisodeStore(run.rd.transitions)
    train, held = ReplayBuffer(run.family, tasks), []
    for entry in files:
        columns = load_checkpoint(store.path(entry["episode"]))
        if entry["episode"] < cut:
            train.extend(columns)
        else:
            held.append(ReplayBuffer(run.family, tasks))
            held[-1].extend(columns)
    return train, held


@torch.no_grad()
def score(structure, held: list[ReplayBuffer], horizon: int) -> dict[str, float]:
    joined = ReplayBuffer(held[0].family, held[0].tasks)
    for ep in held:
        joined.extend(ep.columns(len(ep)))
    errors = one_step_errors(structure, joined)
    out = {k: v for k, v in errors.items() if not isinstance(v, list)}
    out["dynamics_mse"] = sum(errors["dynamics_mse"]) / len(errors["dynamics_mse"])
    preds, trues, win_p, win_t = [], [], [], []
    for ep in held:
        fn = transition_trace(structure, ep, None, "posterior").nodes["reward"]["fn"]
        median = fn.mean if structure.reward.log_offset is None else fn.icdf(torch.tensor(0.5))
        p, t = median.reshape(-1, len(ep)).mean(0), ep.reward.reshape(-1)
        preds.append(p), trues.append(t)
        for s in range(0, max(1, len(t) - horizon + 1), 5):
            win_p.append(p[s:s + horizon].sum()), win_t.append(t[s:s + horizon].sum())
    p, t = torch.cat(preds), torch.cat(trues)
    far = t < 0.01
    out["far_spearman"] = spearman(p[far], t[far]) if far.sum() > 2 else math.nan
    out["window_spearman"] = spearman(torch.stack(win_p), torch.stack(win_t))
    return {k: round(v, 4) for k, v in out.items()}


def curve(run: FittedRun, trainer: Trainer, train: ReplayBuffer, held: list[ReplayBuffer],
          steps: int, every: int, seed: int) -> list[dict]:
    structure, t = trainer.structure, run.cfg.train
    rows = [{"step": 0, **score(structure, held, run.cfg.planner.horizon)}]
    print(json.dumps(rows[-1]), flush=True)
    reseed(seed)
    generator = torch.Generator().manual_seed(seed)
    losses: list[float] = []

    def look(step: int, loss: float) -> None:
        losses.append(loss)
        if (step + 1) % every == 0:
            recent = losses[-50:]
            rows.append({"step": step + 1, "train_loss": round(sum(recent) / len(recent), 4),
                         **score(structure, held, run.cfg.planner.horizon)})
            print(json.dumps(rows[-1]), flush=True)

    trainer.fit(train, steps, t.batch_size, generator, callback=look)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--warm", type=int, default=3000)
    ap.add_argument("--fresh", type=int, default=4500)
    ap.add_argument("--every", type=int, default=250)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    results = []
    for rd in args.runs:
        run = FittedRun.load(rd, rewrites_summary=False)
        train, held = split(run)
        print(f"{rd}: warm, {len(train)} transitions, {sum(map(len, held))} held out", flush=True)
        warm = curve(run, run.learner.trainers[0], train, held, args.warm, args.every,
                     seed_for(run.cfg, "train", 1000))
        pyro.clear_param_store()
        reseed(seed_for(run.cfg, "init", 0))  # as the fit built its models
        fresh_learner = make_learner(own_structure(run.rd, run.cfg), run.family,
                                     run.learner.tasks, run.learner.obs_dim,
                                     run.learner.act_dim)
        print(f"{rd}: fresh", flush=True)
        fresh = curve(run, fresh_learner.trainers[0], train, held,
                      args.fresh, args.every, seed_for(run.cfg, "train", 1001))
        results.append({"run": str(rd), "train_steps": run.cfg.train.steps,
                        "transitions": len(train), "warm": warm, "fresh": fresh})
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
