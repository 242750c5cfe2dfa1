"""A fitted GHP-MDP run, loaded, and the paper's test-time protocol on unseen tasks.

Perez, Such, Karaletsos, AAAI 2020, Section 3.3: on an unseen task, a fresh test latent starts
at the prior and, with the nets frozen, every ``adapt.every`` steps ``adapt.iterations`` SVI
steps on the task's data so far at ``adapt.lr_multiplier`` the training learning rate (the
paper's 5x; the cartpole family's ``cpu`` preset 50x every 5 steps) fit its guide, while the
agent plans with the done penalty of the test phase (-100). The posterior and the data carry
over between a task's episodes. The Specialist meets the task with a model learned from
scratch instead (:mod:`ghp_pyro.learners`).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import pyro
import torch

from ghp_pyro.agents import Agent, make_agent
from ghp_pyro.buffer import Context, ReplayBuffer
from ghp_pyro.checkpoint import CheckpointError, load_checkpoint
from ghp_pyro.config import Config, training_tasks
from ghp_pyro.envs.families import Task, TaskFamily
from ghp_pyro.episodes import (
    FRESH_WEIGHTS_INDEX,
    Episode,
    adapt_episode_index,
    env_dims,
    reseed,
    run_tasks,
    seed_for,
)
from ghp_pyro.evaluation import TestableRun, TestClock
from ghp_pyro.learners import Learner, check_fit_checkpoint, make_learner
from ghp_pyro.oracle import episode_line, oracle_episodes, oracle_returns
from ghp_pyro.run_dir import RunDir, RunError, on_device, own_structure, run_family
from ghp_pyro.switching import ChangeHandling, Schedule, Switch


@dataclass
class FittedRun(TestableRun):
    """A fitted run, loaded: its config, directory, family, env and learner."""

    cfg: Config
    rd: RunDir
    family: TaskFamily
    env: gym.Env
    learner: Learner
    takes_schedule = True

    @classmethod
    def load(cls, run_dir: str | os.PathLike, device: str | None = None, *,
             rewrites_summary: bool = True) -> FittedRun:
        """The run in ``run_dir`` at its last checkpoint, on ``device`` (default: its own).

        Everything an adaptation or evaluation reads or rewrites is checked here, before any
        episode: the config, the checkpoint and (``rewrites_summary``: an evaluation rewrites
        it at its end; plots that only read the guide pass ``False``) ``summary.json``.

        :raises RunError: when ``run_dir`` holds no run, or its ``summary.json`` is unreadable.
        :raises CheckpointError: when its checkpoint is missing, unreadable, foreign, lacks
            what a fit's holds, or does not fit the run's structure.
        """
        rd = RunDir(run_dir)
        if not rd.config.exists():
            raise RunError(f"{rd.path} is not a run directory (no config.yaml)")
        cfg = on_device(Config.load(rd.config), device, rd.path)
        if rewrites_summary:
            rd.check_summary(f"ghp-pyro fit --resume --run-dir {rd.path}")
        state = load_checkpoint(rd.checkpoint)
        check_fit_checkpoint(state, rd.checkpoint)
        if state.get("env") != cfg.env:
            raise CheckpointError(f"{rd.checkpoint} belongs to env {state.get('env')}, "
                                  f"not {cfg.env}")
        pyro.clear_param_store()
        family = run_family(rd, cfg.env)  # the run's own copy of a family file
        tasks = training_tasks(cfg, family)
        env = family.make_env(tasks[0])
        built = own_structure(rd, cfg)  # the run's own copy of a structure file
        learner = make_learner(built, family, tasks, *env_dims(env))
        learner.restore(state, rd.checkpoint)
        return cls(cfg, rd, family, env, learner)

    def agent(self, task: Task | None = None, phase: str = "test",
              latents: dict[str, Any] | None = None) -> Agent:
        """An agent for a training task, or (``task=None``) for the (first) adapted test task,
        planning with the settings of ``phase``.

        :param latents: latent sites to plan with at fixed values instead of the guide's
            draws, e.g. ``{"z_goal_x": [0.3, -1.0]}`` (say, a trained value's posterior mean
            from :meth:`posterior`); the other sites are drawn as usual.
        :raises RunError: naming the valid sites, for a site the structure does not have.
        """
        if task is None:
            structure = self.learner.structures[0]
            context = Context.test(self.family, 0, structure.test_tasks)
        else:
            structure, context = self.learner.structure_for(task), self.learner.context_for(task)
        fixed = None
        if latents:
            sites = structure.posterior()
            unknown = [s for s in latents if s not in sites]
            if unknown:
                raise RunError(f"no latent site {', '.join(map(repr, unknown))} in this run; "
                               f"valid: {', '.join(sites) or '(none)'}")
            device = structure.dynamics.input_loc.device
            fixed = {s: torch.as_tensor(v, dtype=torch.float32, device=device)
                     for s, v in latents.items()}
        return make_agent(structure, self.env, self.cfg, self.family, phase, context, fixed,
                          tasks=[task])

    def posterior(self, factor: str, value: float) -> tuple[torch.Tensor, torch.Tensor]:
        """The trained posterior ``(loc, scale)`` of ``factor``'s latent at one of its values,
        e.g. ``run.posterior("pole_length", 0.7)`` (site ``z_<factor>``, plated over the
        factor's values, as the structured model's).

        :raises RunError: for a factor or value the family does not have, or a structure
            without such a site (e.g. the joint model, whose latents are per task).
        """
        structure = self.learner.structures[0]
        names = [f.name for f in self.family.factors]
        if factor not in names:
            raise RunError(f"unknown factor {factor!r}; valid: {', '.join(names)}")
        values = self.family.factor(factor).all_values
        if value not in values:
            raise RunError(f"{factor} has no value {value!r}; valid: "
                           f"{', '.join(map(str, values))}")
        sites = structure.posterior() if structure.has_latents else {}
        site = f"z_{factor}"
        if site not in sites or sites[site][0].dim() < 2 or len(sites[site][0]) != len(values):
            raise RunError(f"{self.cfg.structure} has no latent per value of {factor} "
                           f"(no site {site} plated over its values); its sites: "
                           f"{', '.join(sites) or '(none)'}")
        loc, scale = sites[site]
        i = self.family.factor(factor).index(value)
        return loc[i], scale[i]

    def test_episodes(self, evaluation: bool) -> int:
        return self.cfg.adapt.eval_episodes if evaluation else self.cfg.adapt.episodes

    def adapt_tasks(self, tasks: list[Task], episodes: int, clock: TestClock,
                    schedule: Schedule | None = None) -> Iterator[dict]:
        """Meet every task of ``tasks`` at once: their episodes run in lockstep, each task with
        its own test latents (or fresh model), data and adaptation rounds; lines come episode
        by episode, in the order of ``tasks``.

        :param schedule: changes of the tasks during their episodes, and how the adapter
            handles them (:mod:`ghp_pyro.switching`); ``None``: the plain adaptation.
        """
        cfg = self.cfg
        family = self.family
        reseed(seed_for(cfg, "adapt", FRESH_WEIGHTS_INDEX))  # a Specialist's fresh weights
        learner = TestTimeLearner(self, tasks)
        changes = None if schedule is None or schedule.is_plain else ChangeHandling(
            learner.model, learner.contexts, schedule, cfg.adapt.every,
            [seed_for(cfg, "detector", ti) for ti in range(len(tasks))])
        data = [ReplayBuffer(family, [task]) for task in tasks]
        envs = [family.make_env(task) for task in tasks]
        for ep in range(episodes):
            seeds = [seed_for(cfg, "adapt", adapt_episode_index(ti, ep))
                     for ti in range(len(tasks))]
            switch = None if changes is None else schedule.switch_in(ep)
            # the oracle from each episode's start state; on a switched schedule told of the
            # change at the switch (before the episode's draws: they stay the agent's)
            oracles = (oracle_returns(cfg, family, self.env, tasks, "test", self.rd.oracle,
                                      start_seeds=seeds) if switch is None else
                       oracle_episodes(cfg, family, self.env, tasks, "test", self.rd.oracle,
                                       switch=switch, start_seeds=seeds))
            reseed(seed_for(cfg, "adapt", ep))
            learner.agent.reset()

            def on_step(episodes_so_far: list[Episode], stepped: list[int],
                        switch: Switch | None = switch, ep: int = ep) -> None:
                # Tasks in lockstep have taken the same number of steps.
                steps = len(episodes_so_far[stepped[0]])
                if switch is not None and steps == switch.step:  # from the next step on
                    for i in stepped:
                        after = switch.task_after(family, tasks[i])
                        family.set_task(envs[i], after)
                if steps % cfg.adapt.every == 0:
                    so_far = {}
                    for i in stepped:  # earlier episodes plus this one up to now
                        so_far[i] = data[i].copy()
                        episodes_so_far[i].add_to(so_far[i], tasks[i])
                    if changes is not None:  # detect; reset; adapt on the data since
                        so_far = changes.before_round(so_far, ep, steps)
                    learner.update_tasks(so_far)

            played = run_tasks(envs, family, tasks, learner.agent.act_tasks,
                               cfg.loop.episode_steps, seeds, on_step)
            total = clock.total_steps
            for i, (task, episode) in enumerate(zip(tasks, played)):
                episode.add_to(data[i], task)
                oracle = oracles[i] if switch is not None else None  # the switched one's
                line = episode_line(ep, "adapt", task, episode, total, clock.wall(),
                                    oracles[i] if switch is None
                                    else None if oracle is None else oracle["return"])
                total = line["total_steps"]
                line["adapt_rounds"] = learner.rounds[i]
                line["posterior"] = learner.posterior(i)
                line["posterior_trace"], learner.trace[i] = learner.trace[i], []
                if changes is not None:
                    line.update(changes.episode_metrics(i, ep, episode, switch, family, task,
                                                        oracle))
                yield line


class TestTimeLearner:
    """What a run does on unseen tasks met together: infer each one's latents, or (Specialist)
    learn a model of each from scratch; one agent plans them all in lockstep.

    :param run: the trained run.
    :param tasks: the unseen tasks (or one task).
    """

    def __init__(self, run: FittedRun, tasks: Task | list[Task]) -> None:
        self.run = run
        self.tasks = list(tasks) if isinstance(tasks, list) else [tasks]
        self.model = run.learner.for_test_tasks(self.tasks)
        self.contexts = self.model.contexts
        self.agent = make_agent(self.model.structures, run.env, run.cfg, run.family, "test",
                                self.contexts, tasks=self.tasks)
        self.rounds = [0] * len(self.tasks)
        # each task's test latent means after each of its rounds
        self.trace: list[list[dict[str, list]]] = [[] for _ in self.tasks]

    def update_tasks(self, data: dict[int, ReplayBuffer]) -> None:
        """One round of test-time learning of the tasks ``data`` names (index -> its data so
        far), together."""
        cfg = self.run.cfg
        self.model.update(data, cfg.adapt.iterations, cfg.train.batch_size)
        for i in data:
            self.rounds[i] += 1
            snapshot = self.posterior(i)
            if snapshot:
                self.trace[i].append({site: loc for site, (loc, _) in snapshot.items()})

    def update(self, data: ReplayBuffer) -> None:
        """One round of test-time learning of the (first) task on its data so far."""
        self.update_tasks({0: data})

    def posterior(self, index: int = 0) -> dict[str, list]:
        """``{site: [mean, std]}`` of task ``index``'s test latents (nothing for a model
        without)."""
        return self.model.posterior(index)


#: :class:`FittedRun` by its shorter name, which the README's examples and saved scripts use.
Run = FittedRun
