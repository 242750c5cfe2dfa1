"""How fast the crippled-leg ant walks when the planner plans on the simulator itself.

The crippled-leg family has no model in closed form, so its runs have no oracle. This script
gives it one for a study: the same :class:`~ghp_pyro.planning.CEMPlanner`, with the settings
a fit's training episodes plan with (one particle: the model is deterministic), on MuJoCo's
own dynamics and the env's reward. Each candidate row's state is rebuilt from its observation
(``qpos[2:]``, ``qvel``; the torso's x and y set to 0, which the flat floor makes exact) and
stepped ``frame_skip`` physics steps with :func:`mujoco.rollout.rollout`; its reward is the
env's, the torso's displacement along the task's direction over the step divided by ``dt``,
plus the healthy bonus, less the control cost of the clipped command.

What it answers: the speed along the direction that planner reaches with a perfect model, on
the fit's training tasks and episode length, beside the 0.25 m/s line of
``docs/results/ant_walk`` and the learned models' speeds. Each task plays ``--episodes``
episodes from its own start; speeds are the mean over an episode's steps (``reward_forward``
over steps), as ``scripts/reward_parts.py`` counts them.

Usage::

    python docs/results/ant_walk/true_dynamics.py \\
        --config docs/results/ant_walk/crippled_leg.yaml \\
        --out docs/results/ant_walk/true_dynamics/cpu.json
    python docs/results/ant_walk/true_dynamics.py ... --set planner.population=400 --out ...
    python docs/results/ant_walk/true_dynamics.py --table docs/results/ant_walk/true_dynamics/*.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import torch
from mujoco import rollout

from ghp_pyro.agents import planner_config
from ghp_pyro.config import parse_sets, resolve, training_tasks
from ghp_pyro.envs.ant import HEALTHY_Z_RANGE, LEG_ACTUATORS, canonical_direction
from ghp_pyro.envs.families import get_family
from ghp_pyro.episodes import reseed, run_tasks
from ghp_pyro.files import write_text
from ghp_pyro.planning import CEMPlanner, FunctionModel
from ghp_pyro.provenance import provenance


class SimulatorModel:
    """The ant's true dynamics and reward on planner rows ``[T, R, ...]`` (one row block per
    planned task), stepped by MuJoCo."""

    def __init__(self, env, tasks: list[dict], threads: int) -> None:
        ant = env.unwrapped
        self.model, self.frame_skip, self.dt = ant.model, ant.frame_skip, ant.dt
        self.ctrl_cost_weight = float(ant._ctrl_cost_weight)
        self.healthy_reward = float(ant._healthy_reward)
        self.datas = [mujoco.MjData(self.model) for _ in range(threads)]
        self.nstate = mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        self.nq = self.model.nq
        # motor mask and goal direction per task
        self.mask = np.ones((len(tasks), self.model.nu))
        for i, task in enumerate(tasks):
            if "leg" in task:
                self.mask[i, list(LEG_ACTUATORS[int(task["leg"])])] = 0.0
        angles = [canonical_direction(task["direction"])[1] for task in tasks]
        self.goal = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # [tasks, 2]
        self._goal_velocity: np.ndarray | None = None

    def dynamics(self, obs: torch.Tensor, act: torch.Tensor, z: torch.Tensor,
                 tasks: torch.Tensor) -> torch.Tensor:
        t, r, ds = obs.shape
        o = obs.double().numpy().reshape(t * r, ds)
        command = act.clamp(-1.0, 1.0).double().numpy()
        ctrl = (command * self.mask[tasks.numpy()][:, None, :]).reshape(t * r, 1, -1)
        state = np.zeros((t * r, self.nstate))
        # FULLPHYSICS = [time, qpos, qvel, act]: x, y = 0, then qpos[2:] and qvel from obs
        state[:, 3:1 + self.nq] = o[:, : self.nq - 2]
        state[:, 1 + self.nq: 1 + self.nq + ds - (self.nq - 2)] = o[:, self.nq - 2:]
        out, _ = rollout.rollout(self.model, self.datas, state, ctrl, nstep=self.frame_skip)
        final = out[:, -1]
        xy = final[:, 1:3].reshape(t, r, 2)
        self._goal_velocity = (xy * self.goal[tasks.numpy()][:, None, :]).sum(-1) / self.dt
        next_obs = np.concatenate([final[:, 3:1 + self.nq],
                                   final[:, 1 + self.nq: 1 + self.nq + self.model.nv]], axis=1)
        return torch.as_tensor(next_obs.reshape(t, r, ds), dtype=obs.dtype)

    def reward(self, obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor,
               z: torch.Tensor, tasks: torch.Tensor) -> torch.Tensor:
        height = next_obs[..., 0]
        healthy = (height >= HEALTHY_Z_RANGE[0]) & (height <= HEALTHY_Z_RANGE[1])
        healthy &= torch.isfinite(next_obs).all(-1)
        ctrl_cost = self.ctrl_cost_weight * act.clamp(-1.0, 1.0).square().sum(-1)
        forward = torch.as_tensor(self._goal_velocity, dtype=next_obs.dtype)
        return forward + self.healthy_reward * healthy.to(next_obs.dtype) - ctrl_cost


def play(args: argparse.Namespace) -> dict:
    cfg = resolve(config_file=args.config, sets=parse_sets(args.set), seed=args.seed,
                  structure="structured")
    family = get_family(cfg.env)
    tasks = training_tasks(cfg, family)
    if args.tasks:
        tasks = [tasks[i] for i in args.tasks]
    envs = [family.make_env(t) for t in tasks]
    task_dicts = [t.as_dict() for t in tasks]
    pcfg = planner_config(cfg, "train", particles=1)
    sim = SimulatorModel(envs[0], task_dicts, args.threads)
    planner = CEMPlanner(FunctionModel(sim.dynamics, sim.reward, num_tasks=len(tasks)),
                         torch.as_tensor(envs[0].action_space.low),
                         torch.as_tensor(envs[0].action_space.high), pcfg,
                         termination_fn=family.termination)
    episodes = []
    start = time.perf_counter()
    for episode in range(args.episodes):
        reseed(args.seed * 1000 + episode)
        planner.reset(len(tasks))

        def act(obs, active):
            return planner.plan_tasks(torch.as_tensor(obs, dtype=torch.float32),
                                      tasks=active).numpy()

        seeds = [args.seed * 1000 + 100 * episode + i for i in range(len(tasks))]
        played = run_tasks(envs, family, tasks, act, cfg.loop.episode_steps, seeds)
        for task, e in zip(tasks, played, strict=True):
            parts = e.reward_parts()
            episodes.append({"episode": episode, "task": str(task), "steps": len(e),
                             "return": round(e.ret, 3),
                             "speed": round(parts["forward"] / len(e), 4), "parts": parts})
            print(f"episode {episode} {task}: speed {episodes[-1]['speed']:+.3f} m/s, "
                  f"return {e.ret:.1f} over {len(e)} steps", flush=True)
    return {"config": args.config, "sets": list(args.set), "seed": args.seed,
            "planner": dataclasses.asdict(pcfg), "episode_steps": cfg.loop.episode_steps,
            "episodes": episodes, "mean_speed": round(float(np.mean(
                [e["speed"] for e in episodes])), 4),
            "wall_s": round(time.perf_counter() - start, 1), **provenance(),
            "threads": args.threads}


def table(paths: list[Path]) -> str:
    lines = ["| planner | population x iterations, horizon | episodes | speed (m/s), mean "
             "[min, max] over tasks | return | wall (s) |", "|---|---|---:|---|---:|---:|"]
    for path in paths:
        run = json.loads(path.read_text())
        p = run["planner"]
        speeds = [e["speed"] for e in run["episodes"]]
        returns = [e["return"] for e in run["episodes"]]
        lines.append(f"| {path.stem} | {p['population']} x {p['iterations']}, {p['horizon']} | "
                     f"{len(speeds)} | {np.mean(speeds):+.3f} [{min(speeds):+.3f}, "
                     f"{max(speeds):+.3f}] | {np.mean(returns):.1f} | {run['wall_s']:.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="docs/results/ant_walk/crippled_leg.yaml")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--seed", type=int, default=300)
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--tasks", type=int, nargs="*", help="indices into the training tasks")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--table", type=Path, nargs="+", help="print the table of these runs")
    args = parser.parse_args(argv)
    if args.table:
        print(table(args.table))
        return 0
    torch.set_num_threads(args.threads)
    run = play(args)
    print(f"mean speed {run['mean_speed']:+.3f} m/s over {len(run['episodes'])} episodes, "
          f"{run['wall_s']:.0f} s")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_text(args.out, json.dumps(run, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
