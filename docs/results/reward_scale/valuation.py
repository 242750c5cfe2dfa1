"""Why the learned reward plans badly: plans valued by the learned and the true reward.

    python docs/results/reward_scale/valuation.py RUN_DIR... [--tries 4] [--out FILE.json]
    python docs/results/reward_scale/valuation.py --report FILE.json    # the table

For each finished ``cpu`` fit of the cartpole (its final nets and guide) and each training
task, from the start state of the task's last episode: CEM plans, on the learned dynamics,
once with the true reward (plan A) and once with the learned reward (plan B), ``--tries``
times each. Every plan is valued by both rewards on the same predicted trajectories (the
same dynamics, members and latent samples): ``true(A)``, ``learned(A)``, ``true(B)``,
``learned(B)``, each the mean over particles of the H-step sum. ``learned(A) < learned(B)``
while ``true(A) > true(B)``: the learned reward prefers a worse plan on states the dynamics
predict. Training tasks only.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import pyro
import torch

from ghp_pyro.adaptation import FittedRun
from ghp_pyro.agents import make_planner
from ghp_pyro.buffer import task_context
from ghp_pyro.episodes import seed_for


def plan_once(planner, obs, latents) -> torch.Tensor:
    planner.reset(1)
    planner.plan(obs, latents)
    return planner.last_plan(0).clone()  # the plan's mean sequence [H, da]


def value(planner, obs, plan, latents) -> float:
    result = planner.rollout(obs, plan[None], latents)
    return float(result.rewards.sum(0).mean())  # [H, pop, P] -> H-step sum, mean over P


def report(rows: list[dict]) -> None:
    """Per run: how often each reward prefers plan A, and the plans' mean values."""
    print("| run | pairs | true prefers A | learned prefers B | both | true(A) | true(B) | "
          "learned(A) | learned(B) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    runs: dict[str, list[dict]] = {}
    for row in rows:
        runs.setdefault(row["run"], []).append(row)
    for run, rs in [*runs.items(), ("all", rows)]:
        n = len(rs)

        def share(test, rs=rs, n=n) -> str:
            return f"{sum(map(test, rs)) / n:.2f}"

        def mean(key: str, rs=rs, n=n) -> str:
            return f"{sum(r[key] for r in rs) / n:.4f}"

        print(f"| {Path(run).name} | {n} | {share(lambda r: r['true_A'] > r['true_B'])} | "
              f"{share(lambda r: r['learned_B'] > r['learned_A'])} | "
              f"{share(lambda r: r['true_A'] > r['true_B'] and r['learned_B'] > r['learned_A'])}"
              f" | {mean('true_A')} | {mean('true_B')} | {mean('learned_A')} | "
              f"{mean('learned_B')} |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="*")
    ap.add_argument("--tries", type=int, default=4)
    ap.add_argument("--out", default=None)
    ap.add_argument("--report", default=None, help="print the table of a --out file")
    args = ap.parse_args()
    if args.report:
        report(json.loads(Path(args.report).read_text()))
        return
    torch.set_num_threads(1)
    rows = []
    for rd in args.runs:
        run = FittedRun.load(rd, rewrites_summary=False)
        cfg, family = run.cfg, run.family
        tasks = family.split("train", cfg.split_seed)
        structure = run.learner.structure_for(tasks[0])
        last_round = cfg.loop.random_episodes * len(tasks) + (cfg.loop.rounds - 1) * len(tasks)
        for ti, task in enumerate(tasks):
            env = family.make_env(task)
            obs, _ = env.reset(seed=seed_for(cfg, "episode", last_round + ti),
                               options=family.reset_options(task))
            obs = torch.as_tensor(obs, dtype=torch.float32)
            true_planner = make_planner(structure, env, dataclasses.replace(cfg, true_reward=True),
                                        family, "train", tasks=[task])
            learned_planner = make_planner(structure, env, cfg, family, "train")
            context = task_context(family, tasks, task)
            for k in range(args.tries):
                pyro.set_rng_seed(1000 * ti + k)
                latents = structure.latents(context, true_planner.num_latent_samples)
                a = plan_once(true_planner, obs, latents)
                b = plan_once(learned_planner, obs, latents)
                row = {"run": str(rd), "task": str(task), "try": k,
                       "true_A": value(true_planner, obs, a, latents),
                       "learned_A": value(learned_planner, obs, a, latents),
                       "true_B": value(true_planner, obs, b, latents),
                       "learned_B": value(learned_planner, obs, b, latents)}
                rows.append(row)
                print(json.dumps({k2: (round(v, 3) if isinstance(v, float) else v)
                                  for k2, v in row.items()}), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
