"""Is it the learned dynamics or the learned reward that holds the crippled-leg ant back?

    python docs/results/ant_walk/decompose.py RUN_DIR [--episodes 1] [--train-more ROUNDS]
        [--rewards learned,velocity] [--check] [--fresh STEPS [--set KEY=VALUE...]]
        [--out FILE.json]
    python docs/results/ant_walk/decompose.py --table FILE.json...

``RUN_DIR`` is a crippled-leg (or DirectionAnt) fit, finished or not, at its last checkpoint.
Its planner plays ``--episodes`` episodes on each training task, all in lockstep, with each
reward of ``--rewards``, from the same starts:

- **learned**: the fit's dynamics and reward nets, as its next round would plan;
- **velocity reward**: the fit's dynamics nets with the env's reward written on the
  observations: the torso's x-y velocity along the task's direction, the mean of its value
  at the step's start and its predicted value at the step's end (``obs[13:15]``,
  ``next_obs[13:15]``), the healthy bonus where the predicted torso height is in range, less
  the control cost of the clipped command. The env pays the torso's displacement over the
  step, which that mean approximates; ``--check`` gives the gap between the two on the run's
  own transitions (mean squared error per step, beside the reward net's held-out error in
  ``metrics.jsonl``).

If the velocity reward walks and the learned one does not, the reward net holds the ant back;
if neither walks, the dynamics do. ``--train-more N`` first trains the run's nets, guide and
optimizer N rounds' worth of SVI steps more (``train.steps`` each, warm, as a next round
would) on the data they have, without new episodes: whether more steps on the same data
would walk faster. ``--fresh STEPS`` instead plans with new nets and guide, from the run's
initial weights' seed, trained ``STEPS`` SVI steps on the checkpoint's data, with the run's
settings and ``--set`` ones (e.g. ``model.dynamics_hidden=[256,256,256]``): what another
model would plan like from the same data. Speeds are the mean over an episode's steps of the
env's ``reward_forward`` (m/s along the direction), as ``scripts/reward_parts.py`` counts them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import pyro
import torch

from ghp_pyro.adaptation import FittedRun
from ghp_pyro.buffer import EpisodeStore, ReplayBuffer
from ghp_pyro.checkpoint import load_checkpoint
from ghp_pyro.config import Config, merge, parse_sets
from ghp_pyro.envs.ant import HEALTHY_Z_RANGE, canonical_direction
from ghp_pyro.episodes import env_dims, reseed, run_tasks, seed_for
from ghp_pyro.files import write_text
from ghp_pyro.learners import make_learner


def velocity_reward(run: FittedRun):
    """The env's reward on predicted observations, as a planner's known reward:
    ``(obs, act, next_obs [T, R, ...], z, tasks [T]) -> [T, R]``."""
    angles = [canonical_direction(t["direction"])[1] for t in run.learner.tasks]
    goal = torch.tensor([[np.cos(a), np.sin(a)] for a in angles], dtype=torch.float32)
    ant = run.env.unwrapped
    ctrl_weight, healthy_bonus = float(ant._ctrl_cost_weight), float(ant._healthy_reward)

    def reward(obs, act, next_obs, z, tasks):
        velocity = 0.5 * (obs[..., 13:15] + next_obs[..., 13:15])  # over the step, as the env's
        forward = (velocity * goal[tasks][:, None, :]).sum(-1)
        height = next_obs[..., 0]
        healthy = (height >= HEALTHY_Z_RANGE[0]) & (height <= HEALTHY_Z_RANGE[1])
        ctrl = ctrl_weight * act.clamp(-1.0, 1.0).square().sum(-1)
        return forward + healthy_bonus * healthy.to(next_obs.dtype) - ctrl

    return reward


def stored_data(run: FittedRun) -> tuple[ReplayBuffer, int]:
    """The data the run's checkpoint has trained on, and how many rounds it took."""
    state = load_checkpoint(run.rd.checkpoint)
    buffer, entries = EpisodeStore(run.rd.transitions).load(run.family, state["buffer"])
    return buffer, len(entries) // len(run.learner.tasks)


def check(run: FittedRun, buffer: ReplayBuffer) -> dict:
    """The velocity reward against the env's on every transition of ``buffer``."""
    reward = velocity_reward(run)
    errors = []
    for slot, task in enumerate(run.learner.tasks):
        rows = buffer.of_task(task)
        r = reward(rows.obs[None], rows.act[None], rows.next_obs[None], None,
                   torch.tensor([slot]))[0]
        errors.append((r - rows.reward.reshape(-1)).square())
    squared = torch.cat(errors)
    return {"transitions": len(squared), "mse": round(float(squared.mean()), 5)}


def play(run: FittedRun, episodes: int, known_reward) -> list[dict]:
    agent = run.learner.agent(run.env, "train")
    agent.planner.model.true_reward = known_reward
    tasks = run.learner.tasks
    envs = [run.family.make_env(t) for t in tasks]
    out = []
    for episode in range(episodes):
        reseed(10_000 + episode)
        agent.reset()
        seeds = [10_000 + 100 * episode + i for i in range(len(tasks))]
        played = run_tasks(envs, run.family, tasks, run.learner.policy(agent, tasks),
                           run.cfg.loop.episode_steps, seeds)
        for task, e in zip(tasks, played, strict=True):
            out.append({"episode": episode, "task": str(task), "steps": len(e),
                        "return": round(e.ret, 3),
                        "speed": round(e.reward_parts()["forward"] / len(e), 4)})
    return out


def train_more(run: FittedRun, buffer: ReplayBuffer, done: int, rounds: int) -> list[float]:
    """``rounds`` more rounds' training on ``buffer``, after the run's ``done``; their losses."""
    return [run.learner.train(buffer, done + k)["train_loss"] for k in range(rounds)]


def table(paths: list[Path]) -> str:
    """Per training task, each file's speed (one column per planner and file; the mean over
    its episodes), and their means with a paired difference against the first column."""
    columns = []
    for path in paths:
        result = json.loads(path.read_text())
        more = result.get("train_more", {}).get("rounds", 0)
        fresh = result.get("fresh")
        for name in ("learned", "velocity"):
            if name in result:
                label = f"{path.stem}: {name}" + (f", +{more} rounds' steps" if more else "")
                if fresh:
                    label += f", new nets {' '.join(fresh['sets'])} {fresh['steps']} steps"
                speeds: dict[str, list[float]] = {}
                for e in result[name]:
                    speeds.setdefault(e["task"], []).append(e["speed"])
                episodes = len(next(iter(speeds.values())))
                label += f" ({episodes} episodes)" if episodes > 1 else ""
                columns.append((label, {t: float(np.mean(v)) for t, v in speeds.items()}))
    tasks = list(columns[0][1])
    lines = ["| task | " + " | ".join(label for label, _ in columns) + " |",
             "|---|" + "---:|" * len(columns)]
    lines += [f"| {t} | " + " | ".join(f"{c[t]:+.3f}" for _, c in columns) + " |" for t in tasks]
    first = np.array([columns[0][1][t] for t in tasks])
    means = []
    for _, c in columns:
        x = np.array([c[t] for t in tasks])
        d = x - first
        se = d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("nan")
        paired = f" ({d.mean():+.3f} +- {se:.3f})" if d.any() else ""
        means.append(f"{x.mean():+.3f}{paired}")
    lines.append("| mean (paired difference +- its standard error over tasks) | "
                 + " | ".join(means) + " |")
    return "\n".join(lines)


def fresh_learner(run: FittedRun, buffer: ReplayBuffer, done: int, steps: int,
                  sets: dict) -> float:
    """Replace the run's learner by a new one of the run's settings and ``sets``, trained
    ``steps`` SVI steps on ``buffer`` (as round ``done``); its last loss."""
    cfg = Config.from_dict(merge(run.cfg.to_dict(), merge(sets, {"train": {"steps": steps}})))
    pyro.clear_param_store()
    reseed(seed_for(cfg, "init", 0))
    run.learner = make_learner(cfg, run.family, run.learner.tasks, *env_dims(run.env))
    run.cfg = cfg
    return run.learner.train(buffer, done)["train_loss"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, nargs="?")
    parser.add_argument("--table", type=Path, nargs="+", help="print the table of these files")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--check", action="store_true",
                        help="also the velocity reward's error on the run's transitions")
    parser.add_argument("--train-more", type=int, default=0, metavar="ROUNDS")
    parser.add_argument("--fresh", type=int, default=0, metavar="STEPS")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--rewards", default="learned,velocity",
                        help="which planners play, of learned and velocity")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    if args.table:
        print(table(args.table))
        return 0
    if args.run_dir is None:
        parser.error("give a RUN_DIR, or --table FILE...")
    torch.set_num_threads(args.threads)
    run = FittedRun.load(args.run_dir, rewrites_summary=False)
    buffer, done = stored_data(run)
    result = {"run": str(args.run_dir), "rounds_trained": done}
    if args.check:
        result["velocity_reward_check"] = check(run, buffer)
        print("velocity reward against the env's:", result["velocity_reward_check"], flush=True)
    if args.train_more:
        start = time.perf_counter()
        result["train_more"] = {"rounds": args.train_more, "losses": train_more(
            run, buffer, done, args.train_more)}
        print(f"trained {args.train_more} rounds more in {time.perf_counter() - start:.0f} s, "
              f"losses {result['train_more']['losses']}", flush=True)
    if args.fresh:
        start = time.perf_counter()
        loss = fresh_learner(run, buffer, done, args.fresh, parse_sets(args.set))
        result["fresh"] = {"steps": args.fresh, "sets": list(args.set), "loss": loss}
        print(f"trained new nets {args.fresh} steps in {time.perf_counter() - start:.0f} s, "
              f"loss {loss:.2f}", flush=True)
    planners = {"learned": None, "velocity": velocity_reward(run)}
    with torch.no_grad():
        for name in args.rewards.split(","):
            known = planners[name]
            start = time.perf_counter()
            result[name] = play(run, args.episodes, known)
            speeds = [e["speed"] for e in result[name]]
            print(f"{name}: speed {np.mean(speeds):+.3f} m/s [{min(speeds):+.3f}, "
                  f"{max(speeds):+.3f}] over {len(speeds)} episodes, "
                  f"{time.perf_counter() - start:.0f} s", flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_text(args.out, json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
