"""The learners of a fit: the models trained on the training tasks, and what each brings to an
unseen task.

Two strategies behind one interface (:class:`Learner`):

- :class:`SharedLearner`: one structure on all training tasks (joint, structured, generalist,
  or a user's). At test time its nets are frozen and only a fresh test latent is inferred
  (:class:`LatentInference`).
- :class:`SpecialistLearner`: the paper's Specialist, one Generalist per training task, each on
  its own task's data (``train.specialist_steps`` steps a round when set). At test time it
  meets an unseen task with a new model learned from scratch (:class:`FreshModel`).
"""

from __future__ import annotations

import os
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import pyro
import torch

from ghp_pyro.agents import Agent, check_true_reward, make_agent
from ghp_pyro.buffer import Context, ReplayBuffer, task_context
from ghp_pyro.checkpoint import CheckpointError, missing_keys
from ghp_pyro.config import Config, ConfigError, training_tasks
from ghp_pyro.envs.families import Task, TaskFamily
from ghp_pyro.episodes import TaskPolicy, env_dims, reseed, seed_for
from ghp_pyro.inference import Adapter, Trainer
from ghp_pyro.models import Generalist, load_structure
from ghp_pyro.run_dir import RunError
from ghp_pyro.structure import Structure
from ghp_pyro.structure_checks import StructureError, first_line
from ghp_pyro.switching import schedule_for

SPECIALIST = "specialist"

#: What a fit's checkpoint holds (``loop.fit`` writes it after every round).
FIT_CHECKPOINT_KEYS = ("env", "structure", "episode", "total_steps", "wall_s", "learner",
                       "buffer")
#: What a learner's state dict holds (:meth:`Learner.state_dict`).
LEARNER_KEYS = ("structures", "optimizers")


def check_fit_checkpoint(state: dict[str, Any], path: str | os.PathLike) -> None:
    """A loaded checkpoint (``path``'s) must be a GHP-MDP fit's: not another algorithm's (a
    PEARL checkpoint copied into a fit's run directory), and with every key a fit writes.

    :raises CheckpointError: in one line, naming ``path`` and what is foreign or missing.
    """
    algorithm = state.get("algorithm")  # a fit's checkpoint names none; PEARL's says "pearl"
    if algorithm is not None:
        name = "PEARL" if algorithm == "pearl" else repr(algorithm)
        raise CheckpointError(f"{path} is a {name} checkpoint, not a GHP-MDP fit's: a "
                              "checkpoint belongs in the run directory that wrote it")
    missing = missing_keys(state, FIT_CHECKPOINT_KEYS, {"learner": LEARNER_KEYS})
    if missing:
        raise CheckpointError(f"{path} is not a complete checkpoint of a fit: it lacks "
                              f"{', '.join(missing)}")


class TestTimeModel(Protocol):
    """What a learner brings to unseen tasks met together: the structure (or one per task) to
    plan with, each task's context, and a round of test-time learning on the data so far of
    the tasks that ask for one (by their index in the list of tasks)."""

    structures: Structure | list[Structure]
    contexts: list[Context]

    def update(self, data: dict[int, ReplayBuffer], iterations: int, batch_size: int
               ) -> None: ...

    def posterior(self, index: int) -> dict[str, list]: ...


class LatentInference:
    """Infer fresh test latents, starting at the prior, with the trained nets frozen: one
    guide per test task, all fitted by the same SVI steps (:class:`~ghp_pyro.inference.Adapter`).
    """

    def __init__(self, structure: Structure, family: TaskFamily, lr: float,
                 num_particles: int, num_tasks: int = 1) -> None:
        self.structures = structure
        self.adapter = Adapter(structure, lr, num_particles, num_tasks)
        self.contexts = self.adapter.contexts

    def update(self, data: dict[int, ReplayBuffer], iterations: int, batch_size: int) -> None:
        self.adapter.step_tasks(data, iterations, batch_size)

    def posterior(self, index: int) -> dict[str, list]:
        """``{site: [mean, std]}`` of test task ``index``'s latents (nothing without)."""
        if not self.structures.has_latents:
            return {}
        return {site: [loc[index].tolist(), scale[index].tolist()]
                for site, (loc, scale) in self.structures.posterior(test=True).items()}


class FreshModels:
    """Learn a new Generalist per unseen task on its data alone (the Specialist's test time);
    they plan together, stacked (:class:`~ghp_pyro.planning.LearnedModel` with one pair of
    nets per task)."""

    def __init__(self, cfg: Config, family: TaskFamily, tasks: list[Task], obs_dim: int,
                 act_dim: int, lr: float) -> None:
        pyro.get_param_store().clear()  # the trained specialists are not used here
        self.structures = [Generalist(family, [t], obs_dim, act_dim, cfg.model,
                                      name=f"specialist_test{i}").to(cfg.device)
                           for i, t in enumerate(tasks)]
        self.trainers = [Trainer(s, lr, cfg.train.weight_decay, cfg.train.num_particles)
                         for s in self.structures]
        self.contexts = [task_context(family, [t], t) for t in tasks]

    def update(self, data: dict[int, ReplayBuffer], iterations: int, batch_size: int) -> None:
        for i, buffer in data.items():
            self.trainers[i].fit(buffer, iterations, batch_size)

    def posterior(self, index: int) -> dict[str, list]:
        return {}


class Learner:
    """The models of a run and their trainers.

    :param cfg: the run's configuration.
    :param family: the task family.
    :param tasks: the training tasks.
    :param structures: the models, one per trainer.
    :param obs_dim: observation size.
    :param act_dim: action size.
    """

    def __init__(self, cfg: Config, family: TaskFamily, tasks: list[Task],
                 structures: list[Structure], obs_dim: int, act_dim: int) -> None:
        self.cfg, self.family, self.tasks = cfg, family, list(tasks)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.structures = structures
        for s in self.structures:
            s.to(cfg.device)
        t = cfg.train
        self.trainers = [Trainer(s, t.lr, t.weight_decay, t.num_particles,
                                 (t.holdout_fraction, t.eval_every, t.patience, t.stop_on))
                         for s in self.structures]
        self._loaded_optim: list[dict[str, Any]] = [{} for _ in self.trainers]
        # the weights each round starts from with train.fresh_start (those of the run's seed)
        self._initial = ([{k: v.detach().clone() for k, v in s.state_dict().items()}
                          for s in self.structures] if t.fresh_start else None)

    def start_round(self) -> None:
        """Before a round's training: with ``train.fresh_start``, every trainer back to its
        initial weights and a fresh optimizer; else nothing (warm from the last round)."""
        if self._initial is None:
            return
        for i, (trainer, weights) in enumerate(zip(self.trainers, self._initial, strict=True)):
            trainer.restart(weights)
            self._loaded_optim[i] = {}

    def structure_for(self, task: Task) -> Structure:
        """The model that plans on training task ``task``."""
        raise NotImplementedError

    def context_for(self, task: Task) -> Context:
        """``task``'s context in the model that plans on it."""
        raise NotImplementedError

    def train(self, buffer: ReplayBuffer, round_index: int) -> dict[str, float]:
        """Training round ``round_index`` on all data so far."""
        raise NotImplementedError

    def round_streams(self, round_index: int) -> torch.Generator:
        """Seed a training round's two streams apart: the global one (the ELBO's latent and
        guide draws) and the returned generator (the minibatches' bootstrap indices)."""
        reseed(seed_for(self.cfg, "train", round_index))
        return torch.Generator().manual_seed(seed_for(self.cfg, "bootstrap", round_index))

    def agent(self, env: gym.Env, phase: str) -> Agent:
        """An agent planning all training tasks in lockstep (task slot ``i``: ``tasks[i]``)."""
        raise NotImplementedError

    def policy(self, agent: Agent, tasks: list[Task]) -> TaskPolicy:
        """The lockstep policy of ``agent`` on ``tasks`` (some of the training tasks, in the
        order of the envs that play them)."""
        slots = [self.tasks.index(t) for t in tasks]
        return lambda obs, active: agent.act_tasks(obs, [slots[i] for i in active])

    def for_test_tasks(self, tasks: list[Task]) -> TestTimeModel:
        """What the run brings to the unseen ``tasks``, met together, learning at the test
        learning rate."""
        raise NotImplementedError

    def test_lr(self) -> float:
        return self.cfg.train.lr * self.cfg.adapt.lr_multiplier

    def _fit(self, trainer: Trainer, data: ReplayBuffer, steps: int,
             gen: torch.Generator) -> float:
        out = trainer.fit(data, steps, self.cfg.train.batch_size, gen)
        return float(np.mean(out[-50:]))

    def state_dict(self) -> dict[str, Any]:
        # A loaded optimizer state waits in Pyro until the parameter's first step, and
        # get_state() leaves it out: a checkpoint written before the next training round
        # (a resumed fit's remaining episodes) would lose Adam's moments.
        optimizers = [{**pending, **t.optim.get_state()}
                      for pending, t in zip(self._loaded_optim, self.trainers, strict=True)]
        if any(None in opt for opt in optimizers):
            # Pyro names the state by the global store, which another run's load cleared.
            raise RunError("the global param store was cleared since this run last trained "
                           "(another run was loaded or fitted): its optimizer state has no "
                           "names to save; save a run before loading another")
        return {
            "structures": [s.state_dict() for s in self.structures],
            "optimizers": optimizers,
            "pyro_names": [s._pyro_name for s in self.structures],
        }

    def restore(self, checkpoint: dict[str, Any], path: str | os.PathLike) -> None:
        """Load the ``learner`` of a fit's checkpoint read from ``path`` (errors name it)."""
        try:
            self.load_state_dict(checkpoint["learner"])
        except CheckpointError as e:
            raise CheckpointError(f"{path}: {e}") from e

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` (a checkpoint's ``learner``).

        :raises CheckpointError: in one line, when it lacks a key, holds another number of
            models, or does not fit the structure.
        """
        if not isinstance(state, dict) or (missing := [k for k in LEARNER_KEYS
                                                       if k not in state]):
            lacks = ", ".join(missing) if isinstance(state, dict) else ", ".join(LEARNER_KEYS)
            raise CheckpointError(f"the checkpoint's learner lacks {lacks}")
        n = len(self.structures)
        for key in (*LEARNER_KEYS, *(["pyro_names"] if "pyro_names" in state else [])):
            value = state[key]
            if not isinstance(value, (list, tuple)) or len(value) != n:
                held = len(value) if isinstance(value, (list, tuple)) else "no list of"
                raise CheckpointError(f"the checkpoint's learner holds {held} {key}, not the "
                                      f"{n} of structure {self.cfg.structure}")
        for s, sd in zip(self.structures, state["structures"], strict=True):
            try:
                s.load_state_dict(sd)
            except RuntimeError as e:  # e.g. a structure file edited after the fit
                detail = " ".join(str(e).split("\n", 1)[-1].split())
                raise CheckpointError(
                    f"the checkpoint does not fit structure {self.cfg.structure} ({detail}); "
                    "was the structure changed after the fit?") from e
        # The optimizer's state is keyed by Pyro parameter names, which carry the structure's
        # name at save time; it may have another now (a name in use gets a suffix).
        saved = state.get("pyro_names", [s.base_name for s in self.structures])
        self._loaded_optim = [_renamed(opt, old, s._pyro_name) for s, opt, old
                              in zip(self.structures, state["optimizers"], saved, strict=True)]
        for t, opt in zip(self.trainers, self._loaded_optim, strict=True):
            t.optim.set_state(opt)


class SharedLearner(Learner):
    """One structure trained on the data of every training task."""

    def __init__(self, cfg: Config, family: TaskFamily, tasks: list[Task], obs_dim: int,
                 act_dim: int) -> None:
        structure = build_structure(load_structure(cfg.structure), cfg, family, tasks,
                                    obs_dim, act_dim)
        super().__init__(cfg, family, tasks, [structure], obs_dim, act_dim)

    def structure_for(self, task: Task) -> Structure:
        return self.structures[0]

    def context_for(self, task: Task) -> Context:
        return task_context(self.family, self.tasks, task)

    def train(self, buffer: ReplayBuffer, round_index: int) -> dict[str, float]:
        self.start_round()
        gen = self.round_streams(round_index)
        loss = self._fit(self.trainers[0], buffer, self.cfg.train.steps, gen)
        return {"train_loss": loss, **self.trainers[0].last_stop}

    def agent(self, env: gym.Env, phase: str) -> Agent:
        contexts = [task_context(self.family, self.tasks, t) for t in self.tasks]
        return make_agent(self.structures[0], env, self.cfg, self.family, phase, contexts,
                          tasks=self.tasks)

    def for_test_tasks(self, tasks: list[Task]) -> TestTimeModel:
        return LatentInference(self.structures[0], self.family, self.test_lr(),
                               self.cfg.train.num_particles, len(tasks))


class SpecialistLearner(Learner):
    """One Generalist per training task, each trained on its own task's data only."""

    def __init__(self, cfg: Config, family: TaskFamily, tasks: list[Task], obs_dim: int,
                 act_dim: int) -> None:
        structures = [Generalist(family, [t], obs_dim, act_dim, cfg.model, name=f"specialist{i}")
                      for i, t in enumerate(tasks)]
        super().__init__(cfg, family, tasks, structures, obs_dim, act_dim)

    def structure_for(self, task: Task) -> Structure:
        return self.structures[self.tasks.index(task)]

    def context_for(self, task: Task) -> Context:
        return task_context(self.family, [task], task)

    def train(self, buffer: ReplayBuffer, round_index: int) -> dict[str, float]:
        self.start_round()
        gen = self.round_streams(round_index)  # one stream through the tasks, in order
        steps = self.cfg.train.specialist_steps
        steps = self.cfg.train.steps if steps is None else steps
        losses = [self._fit(trainer, buffer.of_task(task), steps, gen)
                  for task, trainer in zip(self.tasks, self.trainers)]
        stops = [t.last_stop for t in self.trainers if t.last_stop]
        score = f"heldout_{self.cfg.train.stop_on}"
        return {"train_loss": float(np.mean(losses)), **({
            "stopped_at": float(np.mean([s["stopped_at"] for s in stops])),
            score: round(float(np.mean([s[score] for s in stops])), 4),
        } if stops else {})}

    def agent(self, env: gym.Env, phase: str) -> Agent:
        contexts = [task_context(self.family, [t], t) for t in self.tasks]
        return make_agent(self.structures, env, self.cfg, self.family, phase, contexts,
                          tasks=self.tasks)

    def for_test_tasks(self, tasks: list[Task]) -> TestTimeModel:
        return FreshModels(self.cfg, self.family, tasks, self.obs_dim, self.act_dim,
                           self.test_lr())


def build_structure(cls: type[Structure], cfg: Config, family: TaskFamily, tasks: list[Task],
                    obs_dim: int, act_dim: int) -> Structure:
    """``cls`` built on the training tasks with ``cfg``'s model sizes and ``structure_args``;
    what fails while a user's structure is built is one :class:`StructureError` line."""
    args = dict(cfg.structure_args)
    _check_settings(cfg, family)
    try:
        return cls(family, tasks, obs_dim, act_dim, cfg.model, **args)
    except StructureError:
        raise
    except TypeError as e:
        if args and "keyword argument" in str(e):
            raise StructureError(f"structure_args {', '.join(sorted(args))}: {cls.__name__} "
                                 f"takes no such setting ({first_line(e)})") from e
        raise StructureError(f"{cls.__name__}(...) raises TypeError: {first_line(e)}") from e
    except Exception as e:
        raise StructureError(f"{cls.__name__}(...) raises {type(e).__name__}: "
                             f"{first_line(e)}") from e


def _check_settings(cfg: Config, family: TaskFamily) -> None:
    if cfg.structure_args and not str(cfg.structure).endswith(".py"):
        raise StructureError(f"structure_args ({', '.join(cfg.structure_args)}) are settings of "
                             f"a structure file; the built-in {cfg.structure} takes none")
    check_true_reward(cfg, family)
    try:  # the test's switches, read only when it runs: checked now, not after the fit
        schedule_for(cfg, family)
    except ConfigError as e:
        raise ConfigError(f"adapt.switches: {e}") from None


def check_builds(cfg: Config, family: TaskFamily) -> None:
    """Build ``cfg``'s learner once, its structure's model, guides and nets run on a minibatch,
    so that a structure that cannot be built fails in one line before anything is written.

    :raises StructureError: saying what is wrong.
    """
    _check_settings(cfg, family)
    tasks = training_tasks(cfg, family)
    env = family.make_env(tasks[0])
    try:
        make_learner(cfg, family, tasks, *env_dims(env))
    finally:
        env.close()


def make_learner(cfg: Config, family: TaskFamily, tasks: list[Task], obs_dim: int,
                 act_dim: int) -> Learner:
    """The learner of ``cfg.structure`` (a name, ``specialist``, or a ``.py`` path)."""
    cls = SpecialistLearner if cfg.structure == SPECIALIST else SharedLearner
    return cls(cfg, family, tasks, obs_dim, act_dim)


def _renamed(optim_state: dict[str, Any], old: str, new: str) -> dict[str, Any]:
    """``optim_state`` with the parameter-name prefix ``old.`` replaced by ``new.``."""
    if old == new:
        return optim_state
    return {new + k[len(old):] if isinstance(k, str) and k.startswith(old + ".") else k: v
            for k, v in optim_state.items()}
