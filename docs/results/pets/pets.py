"""PETS assembled from mbrl-lib's own components, played on a fit's tasks, start states and
schedule, to measure the Specialist (the paper's per-task learner) against.

    python docs/results/pets/pets.py RUN_DIR OUT_DIR [--rounds N] [--tasks K] [--quiet]

``RUN_DIR`` is a fit (a Specialist's, usually); PETS plays what that fit played: its training
tasks (the first ``--tasks`` of them), its random episodes and rounds, each episode from the
same start state (the episode seeds of ``ghp_pyro.episodes.seed_for``), the same episode
length, the true reward if the fit planned on it (``true_reward: true``) and else a learned
one, and the fit's planner settings (horizon, population, elites, iterations, alpha,
particles: the `cpu` preset's, which are the oracle's too). Each episode is scored against
the same paired oracle (the machine's cached returns, the fit's own). One PETS agent per
task, each trained only on its own task's data, as the Specialist's models are.

mbrl-lib 0.2.0's pieces, as its ``examples/conf`` build PETS for its cartpole:

- the model: ``mbrl.util.common.create_one_dim_tr_model`` (a ``GaussianMLP`` ensemble of
  ``dynamics_model/gaussian_mlp_ensemble.yaml``: 7 members of 4 hidden layers of 200 units,
  SiLU; the 5 that score best plan, scored on the training data since ``pets_cartpole`` holds
  none out), predicting the change of state and, without the true reward, the reward as one
  more output;
- the training: ``mbrl.models.ModelTrainer`` by ``train_model_and_save_model_and_data``
  with ``overrides/pets_cartpole.yaml``'s learning rate, weight decay, batch size, held-out
  share and patience, once before every round's episode, when the Specialist's models
  train; mbrl-lib's PETS trains ``num_epochs_train_model`` (25) epochs every
  ``freq_train_model`` (50) steps, so a round here trains 25 epochs for each 50 steps of an
  episode (50 for cartpole's 100);
- the planner: ``mbrl.planning.create_trajectory_optim_agent_for_model`` (a
  ``TrajectoryOptimizerAgent`` over ``CEMOptimizer``, trajectory sampling with
  ``fixed_model`` propagation, TS-infinity, as ours) on a ``ModelEnv`` whose termination is
  the family's (the cart off its track).

Install (a virtual environment of its own; ``ghp_pyro`` must be importable in it)::

    python3 -m venv /work/mbrl-venv
    /work/mbrl-venv/bin/pip install torch==2.13.0
    /work/mbrl-venv/bin/pip install --no-deps mbrl==0.2.0
    /work/mbrl-venv/bin/pip install omegaconf hydra-core termcolor
    /work/mbrl-venv/bin/pip install -e .

Writes ``OUT_DIR/metrics.jsonl`` (one line per episode, as a fit's: ``episode``, ``phase``,
``task``, ``round``, ``return``, ``oracle_fraction``, plus ``train_epochs``) and
``OUT_DIR/summary.json`` (the oracle fraction per round, mbrl-lib's settings, the commit and
CPU). ``docs/results/pets/compare.py`` puts it beside the Specialist.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ghp_pyro.config import Config, training_tasks
from ghp_pyro.envs.cartpole import cartpole_termination
from ghp_pyro.envs.families import get_family
from ghp_pyro.episodes import env_dims, reseed, run_tasks, seed_for
from ghp_pyro.oracle import episode_line, oracle_returns
from ghp_pyro.provenance import provenance, versions


def mbrl_config(cfg: Config, learned_reward: bool) -> Any:
    """mbrl-lib's PETS cartpole configuration, read from the installed package's example
    files, with the fit's planner settings."""
    import mbrl
    import omegaconf

    conf = Path(mbrl.__file__).parent / "examples" / "conf"
    load = omegaconf.OmegaConf.load
    out = omegaconf.OmegaConf.create({
        "device": "cpu", "seed": cfg.seed, "debug_mode": False,
        "algorithm": load(conf / "algorithm" / "pets.yaml"),
        "dynamics_model": load(conf / "dynamics_model" / "gaussian_mlp_ensemble.yaml"),
        "overrides": load(conf / "overrides" / "pets_cartpole.yaml"),
    })
    out.algorithm.learned_rewards = learned_reward
    out.dynamics_model.propagation_method = "fixed_model"  # TS-infinity, as ours
    out.dynamics_model._recursive_ = False  # mbrl 0.2.0 passes nested configs on (hydra 1.0)
    plan = cfg.planner
    out.overrides.planning_horizon = plan.horizon
    out.algorithm.num_particles = plan.particles
    out.algorithm.agent = {
        "_target_": "mbrl.planning.TrajectoryOptimizerAgent",
        "action_lb": "???", "action_ub": "???", "planning_horizon": plan.horizon,
        "replan_freq": 1, "verbose": False, "_recursive_": False,
        "optimizer_cfg": {
            "_target_": "mbrl.planning.CEMOptimizer", "num_iterations": plan.iterations,
            "elite_ratio": plan.elite_fraction, "population_size": plan.population,
            "alpha": plan.alpha, "lower_bound": "???", "upper_bound": "???",
            "return_mean_elites": True, "device": "cpu", "clipped_normal": False}}
    return out


class PETSAgent:
    """One task's PETS: its model, replay buffer, trainer and CEM agent."""

    def __init__(self, mcfg: Any, env: Any, reward_fn: Any, seed: int) -> None:
        import mbrl.models
        import mbrl.planning
        import mbrl.util.common

        obs_shape, act_shape = env.observation_space.shape, env.action_space.shape
        torch.manual_seed(seed)
        self.cfg = mcfg
        self.model = mbrl.util.common.create_one_dim_tr_model(mcfg, obs_shape, act_shape)
        self.buffer = mbrl.util.common.create_replay_buffer(
            mcfg, obs_shape, act_shape, rng=np.random.default_rng(seed))
        self.trainer = mbrl.models.ModelTrainer(self.model, optim_lr=mcfg.overrides.model_lr,
                                                weight_decay=mcfg.overrides.model_wd)
        generator = torch.Generator()
        generator.manual_seed(seed)
        model_env = mbrl.models.ModelEnv(
            env, self.model, lambda act, next_obs: cartpole_termination(next_obs)[:, None],
            reward_fn, generator=generator)
        self.agent = mbrl.planning.create_trajectory_optim_agent_for_model(
            model_env, mcfg.algorithm.agent, num_particles=mcfg.algorithm.num_particles)
        self.epochs = 0

    def add(self, episode: Any) -> None:
        for obs, act, next_obs, reward, last in zip(
                episode.obs, episode.act, episode.next_obs, episode.reward,
                [i == len(episode) - 1 for i in range(len(episode))]):
            self.buffer.add(obs, act, next_obs, reward, bool(last and episode.terminated),
                            bool(last and not episode.terminated))

    def train(self, epochs: int) -> None:
        """mbrl-lib's training of the model on the task's data so far, ``epochs`` epochs
        (fewer where its patience stops it)."""
        import mbrl.util.common
        import omegaconf

        overrides = omegaconf.OmegaConf.merge(self.cfg.overrides,
                                              {"num_epochs_train_model": epochs})
        done: list[int] = []
        mbrl.util.common.train_model_and_save_model_and_data(
            self.model, self.trainer, overrides, self.buffer,
            callback=lambda *args: done.append(1))
        self.epochs = len(done)

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.agent.act(obs)


def true_reward_fn(family: Any, task: Any, env: Any) -> Any:
    """mbrl's ``reward_fn(act, next_obs) -> [B, 1]`` from the family's true reward of
    ``task``."""
    reward = family.known_model(task, env)[1]
    return lambda act, next_obs: reward(None, act, next_obs, None).reshape(-1, 1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", type=Path, help="the fit whose tasks and schedule PETS plays")
    p.add_argument("out_dir", type=Path, help="where metrics.jsonl and summary.json go")
    p.add_argument("--rounds", type=int, default=None, help="default: the fit's loop.rounds")
    p.add_argument("--tasks", type=int, default=None, help="the first K training tasks only")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--quiet", action="store_true", help="no line per round")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    import mbrl

    cfg = Config.load(args.run_dir / "config.yaml")
    family = get_family(cfg.env)
    fit_tasks = training_tasks(cfg, family)
    tasks = fit_tasks[:args.tasks]
    rounds = cfg.loop.rounds if args.rounds is None else args.rounds
    if rounds < 1 or not 1 <= (1 if args.tasks is None else args.tasks) <= len(fit_tasks):
        print(f"pets.py: --rounds {rounds} --tasks {args.tasks}: valid: rounds at least 1, "
              f"tasks 1 to {len(fit_tasks)} (the fit's training tasks)", file=sys.stderr)
        raise SystemExit(2)
    envs = [family.make_env(t) for t in tasks]
    mcfg = mbrl_config(cfg, learned_reward=not cfg.true_reward)
    mcfg.overrides.num_steps = (cfg.loop.random_episodes + rounds) * cfg.loop.episode_steps
    agents = [PETSAgent(mcfg, env, true_reward_fn(family, t, env) if cfg.true_reward else None,
                        seed_for(cfg, "init", i)) for i, (t, env) in enumerate(zip(tasks, envs))]
    # mbrl-lib's PETS trains num_epochs_train_model epochs every freq_train_model steps; here
    # a task's model trains once a round, as the Specialist's, for the epochs of its steps.
    over = mcfg.overrides
    epochs = over.num_epochs_train_model * math.ceil(cfg.loop.episode_steps /
                                                     over.freq_train_model)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    metrics = args.out_dir / "metrics.jsonl"
    metrics.write_text("")
    n, total_steps, start = len(fit_tasks), 0, time.time()
    phases = ["random"] * cfg.loop.random_episodes + ["train"] * rounds
    per_round: list[float] = []

    def planned(obs: np.ndarray, active: list[int]) -> list[np.ndarray]:
        return [agents[i].act(o) for i, o in zip(active, obs)]

    for block, phase in enumerate(phases):
        # The fit's schedule: every task once per block; episode indices as the fit's.
        indices = [block * n + i for i in range(len(tasks))]
        round_index = block - cfg.loop.random_episodes
        policy = None
        if phase == "train":
            for agent in agents:
                agent.train(epochs)
                agent.agent.reset()
            policy = planned
        reseed(seed_for(cfg, "episode", indices[0]))
        seeds = [seed_for(cfg, "episode", i) for i in indices]
        episodes = run_tasks(envs, family, tasks, policy, cfg.loop.episode_steps, seeds)
        oracles = oracle_returns(cfg, family, envs[0], tasks, "train",
                                 args.out_dir / "oracle.json", start_seeds=seeds)
        lines = []
        for index, task, episode, oracle, agent in zip(indices, tasks, episodes, oracles,
                                                       agents):
            line = episode_line(index, phase, task, episode, total_steps, time.time() - start,
                                oracle)
            if phase == "train":
                line.update(round=round_index, train_epochs=agent.epochs)
            total_steps = line["total_steps"]
            lines.append(line)
            agent.add(episode)
        with metrics.open("a") as f:
            f.writelines(json.dumps(line) + "\n" for line in lines)
        if phase == "train":
            fractions = [x["oracle_fraction"] for x in lines if x["oracle_fraction"] is not None]
            per_round.append(round(statistics.mean(fractions), 4))
            if not args.quiet:
                print(f"round {round_index + 1}: oracle fraction {per_round[-1]:.3f} "
                      f"({time.time() - start:.0f} s)", flush=True)
    summary = {
        "pets_of": str(args.run_dir), "env": cfg.env, "seed": cfg.seed,
        "true_reward": cfg.true_reward, "tasks": [str(t) for t in tasks], "rounds": per_round,
        "last3": round(statistics.mean(per_round[-3:]), 4), "wall_s": round(time.time() - start),
        "obs_act_dims": env_dims(envs[0]), "mbrl": mbrl.__version__,
        "mbrl_overrides": {k: mcfg.overrides[k] for k in (
            "model_lr", "model_wd", "model_batch_size", "validation_ratio",
            "num_epochs_train_model", "freq_train_model", "patience") if k in mcfg.overrides},
        "epochs_per_round": epochs,
        "dynamics_model": {k: mcfg.dynamics_model[k] for k in (
            "ensemble_size", "num_layers", "hid_size") if k in mcfg.dynamics_model},
        "num_elites": mcfg.overrides.get("num_elites"), "versions": versions(),
        **provenance(), "threads": torch.get_num_threads()}
    (args.out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")


if __name__ == "__main__":
    main()
