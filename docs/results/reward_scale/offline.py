"""The reward net's likelihood, offline: which scale ranks the rewards a planner sums.

    python docs/results/reward_scale/offline.py RUN_DIR... [--steps 3000] [--out FILE.json]

For each finished ``cpu`` fit: a fresh reward net of the run's sizes, trained alone on the
transitions the last round trained on (the run's last 10 episodes held out), the latents fixed
at each task's posterior mean from the run's guide, for each likelihood: a Gaussian over ``r``
(the default) or over ``log(r + c)``. Scored on the held-out episodes: the Spearman rank
correlation of predicted and true reward on the transitions far from the goal (true ``r <
0.01``), of predicted and true sums over windows of the planner's horizon, and the error on
the transitions near the goal (``r > 0.5``). Training tasks only: no split a claim is made on.
"""

from __future__ import annotations

import argparse
import json
import math

import torch

from ghp_pyro.adaptation import FittedRun
from ghp_pyro.buffer import EpisodeStore, ReplayBuffer, task_context
from ghp_pyro.checkpoint import load_checkpoint
from ghp_pyro.nets import GaussianEnsemble

OFFSETS = (None, 1e-2, 1e-4, 1e-6, 1e-8)


def spearman(a: torch.Tensor, b: torch.Tensor) -> float:
    ra, rb = a.argsort().argsort().double(), b.argsort().argsort().double()
    ra, rb = ra - ra.mean(), rb - rb.mean()
    return float((ra * rb).sum() / (ra.norm() * rb.norm()))


def episodes_of(run: FittedRun, files: list[dict], tasks) -> list[ReplayBuffer]:
    out = []
    for entry in files:
        b = ReplayBuffer(run.family, tasks)
        b.extend(load_checkpoint(EpisodeStore(run.rd.transitions).path(entry["episode"])))
        out.append(b)
    return out


def joined(parts: list[ReplayBuffer], family, tasks) -> ReplayBuffer:
    b = ReplayBuffer(family, tasks)
    for p in parts:
        b.extend(p.columns(len(p)))
    return b


def row_latents(run: FittedRun, buf: ReplayBuffer, tasks) -> torch.Tensor:
    structure = run.learner.structure_for(tasks[0])
    contexts = [task_context(run.family, tasks, t) for t in tasks]
    z = structure.latents_of(contexts, 64)["reward"].mean(1)  # [T, d_rew]: the posterior mean
    return z[buf.task_index]


def train(net: GaussianEnsemble, x: torch.Tensor, z: torch.Tensor, r: torch.Tensor,
          steps: int, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    e, n = net.ensemble_size, len(r)
    net.fit_normalizer(x, r[:, None])
    boot = torch.randint(n, (e, n), generator=g)
    decay = [p for name, p in net.named_parameters() if "logvar" not in name]
    opt = torch.optim.Adam([{"params": decay, "weight_decay": 5e-5},
                            {"params": [net.max_logvar, net.min_logvar]}], lr=1e-3)
    for _ in range(steps):
        rows = boot[:, torch.randint(n, (256,), generator=g)]  # [E, B]
        mean, logvar = net((x[rows],), z[rows])
        nll = -net.distribution(mean[..., 0], logvar[..., 0]).log_prob(r[rows]).mean()
        loss = nll + net.logvar_bound_penalty()
        opt.zero_grad()
        loss.backward()
        opt.step()


@torch.no_grad()
def score(net: GaussianEnsemble, episodes: list[ReplayBuffer], zs: list[torch.Tensor],
          horizon: int, median: bool = False) -> dict[str, float]:
    preds, trues, win_p, win_t = [], [], [], []
    for ep, z in zip(episodes, zs):
        x = torch.cat([ep.obs, ep.act, ep.next_obs], -1)
        mean, logvar = net((x,), z)
        likelihood = net.distribution(mean[..., 0], logvar[..., 0])
        p = (likelihood.mean if not median else
             likelihood.icdf(torch.tensor(0.5)) if net.log_offset else mean[..., 0]).mean(0)
        t = ep.reward.reshape(-1)
        preds.append(p), trues.append(t)
        for s in range(0, max(1, len(t) - horizon + 1), 5):
            win_p.append(p[s:s + horizon].sum()), win_t.append(t[s:s + horizon].sum())
    p, t = torch.cat(preds), torch.cat(trues)
    far, near = t < 0.01, t > 0.5
    return {
        "far_spearman": spearman(p[far], t[far]) if far.sum() > 2 else math.nan,
        "window_spearman": spearman(torch.stack(win_p), torch.stack(win_t)),
        "near_mae": float((p[near] - t[near]).abs().mean()) if near.any() else math.nan,
        "far_rows": int(far.sum()), "near_rows": int(near.sum()),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    results = []
    for rd in args.runs:
        run = FittedRun.load(rd, rewrites_summary=False)
        state = load_checkpoint(run.rd.checkpoint)
        tasks = [run.family.parse_task(s) for s in state["buffer"]["tasks"]]
        files = state["buffer"]["episode_files"]
        cut = files[-1]["episode"] - 9
        train_eps = episodes_of(run, [f for f in files if f["episode"] < cut], tasks)
        held_eps = episodes_of(run, [f for f in files if f["episode"] >= cut], tasks)
        data = joined(train_eps, run.family, tasks)
        x = torch.cat([data.obs, data.act, data.next_obs], -1)
        z, r = row_latents(run, data, tasks), data.reward.reshape(-1)
        held_z = [row_latents(run, ep, tasks) for ep in held_eps]
        c = run.cfg.model
        for offset in OFFSETS:
            torch.manual_seed(0)
            net = GaussianEnsemble((x.shape[1],), z.shape[1], 1, c.reward_hidden,
                                   c.ensemble_size, heteroscedastic=c.heteroscedastic_reward,
                                   log_offset=offset)
            train(net, x, z, r, args.steps, seed=0)
            row = {"run": str(rd), "offset": offset,
                   **score(net, held_eps, held_z, run.cfg.planner.horizon),
                   "median": score(net, held_eps, held_z, run.cfg.planner.horizon, True)}
            print(json.dumps(row), flush=True)
            results.append(row)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
