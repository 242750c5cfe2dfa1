"""A fitted GHP-MDP run, loaded, and the paper's test-time protocol on unseen tasks.

Perez, Such, Karaletsos, AAAI 2020, Section 3.3: on an unseen task, a fresh test latent starts
at the prior and, with the nets frozen, every ``adapt.every`` steps ``adapt.iterations`` SVI
steps on the task's data so far at ``adapt.lr_multiplier`` (5x) the training learning rate
fit its guide, while the agent plans with the done penalty of the test phase (-100). The
posterior and the data carry over between a task's episodes. The Specialist meets the task
with a model learned from scratch instead (:mod:`ghp_pyro.learners`).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass

import gymnasium as gym
import pyro

from ghp_pyro.agents import Agent, make_agent
from ghp_pyro.buffer import Context, ReplayBuffer
from ghp_pyro.checkpoint import CheckpointError, load_checkpoint
from ghp_pyro.config import Config
from ghp_pyro.envs.families import Task, TaskFamily, get_family
from ghp_pyro.episodes import Episode, env_dims, reseed, run_episode, seed_for
from ghp_pyro.evaluation import TestableRun, TestClock
from ghp_pyro.learners import Learner, check_fit_checkpoint, make_learner
from ghp_pyro.oracle import episode_line, oracle_return
from ghp_pyro.runs import RunDir, RunError, on_device


@dataclass
class Run(TestableRun):
    """A fitted run, loaded: its config, directory, family, env and learner."""

    cfg: Config
    rd: RunDir
    family: TaskFamily
    env: gym.Env
    learner: Learner

    @classmethod
    def load(cls, run_dir: str | os.PathLike, device: str | None = None, *,
             rewrites_summary: bool = True) -> Run:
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
        family = get_family(cfg.env)
        tasks = family.split("train", cfg.split_seed)
        env = family.make_env(tasks[0])
        learner = make_learner(cfg, family, tasks, *env_dims(env))
        learner.restore(state, rd.checkpoint)
        return cls(cfg, rd, family, env, learner)

    def agent(self, task: Task | None = None, phase: str = "test") -> Agent:
        """An agent for a training task, or (``task=None``) for the adapted test task,
        planning with the settings of ``phase``."""
        if task is None:
            structure, context = self.learner.structures[0], Context.test(self.family)
        else:
            structure, context = self.learner.structure_for(task), self.learner.context_for(task)
        return make_agent(structure, self.env, self.cfg, phase, context)

    def test_episodes(self, evaluation: bool) -> int:
        return self.cfg.adapt.eval_episodes if evaluation else self.cfg.adapt.episodes

    def adapt_task(self, task_index: int, task: Task, episodes: int, clock: TestClock
                   ) -> Iterator[dict]:
        cfg = self.cfg
        reseed(seed_for(cfg, "adapt", task_index * 1000 + 999))  # a Specialist's fresh weights
        learner = TestTimeLearner(self, task)
        data = ReplayBuffer(self.family, [task])
        for ep in range(episodes):
            seed = seed_for(cfg, "adapt", task_index * 1000 + ep)
            reseed(seed)
            learner.agent.reset()

            def on_step(episode: Episode) -> None:
                if len(episode) % cfg.adapt.every == 0:
                    so_far = data.copy()  # earlier episodes plus this one up to now
                    episode.add_to(so_far, task)
                    learner.update(so_far)

            episode = run_episode(self.env, self.family, task, learner.agent.act,
                                  cfg.loop.episode_steps, seed, on_step)
            episode.add_to(data, task)
            line = episode_line(ep, "adapt", task, episode, clock.total_steps, clock.wall(),
                                oracle_return(cfg, self.env, task, "test", self.rd.oracle))
            line["adapt_rounds"] = learner.rounds
            line["posterior"] = learner.posterior()
            line["posterior_trace"], learner.trace = learner.trace, []
            yield line


class TestTimeLearner:
    """What a run does on an unseen task: infer its latents, or (Specialist) learn from scratch.

    :param run: the trained run.
    :param task: the unseen task.
    """

    def __init__(self, run: Run, task: Task) -> None:
        self.run = run
        self.model = run.learner.for_test_task(task)
        self.structure, self.context = self.model.structure, self.model.context
        self.agent = make_agent(self.structure, run.env, run.cfg, "test", self.context)
        self.rounds = 0
        self.trace: list[dict[str, list]] = []  # the test latent's mean after each round

    def update(self, data: ReplayBuffer) -> None:
        """One round of test-time learning on the task's data so far."""
        cfg = self.run.cfg
        self.model.update(data, cfg.adapt.iterations, cfg.train.batch_size)
        self.rounds += 1
        snapshot = self.posterior()
        if snapshot:
            self.trace.append({site: loc for site, (loc, _) in snapshot.items()})

    def posterior(self) -> dict[str, list]:
        """``{site: [mean, std]}`` of the test latents (nothing for a model without)."""
        return self.model.posterior()
