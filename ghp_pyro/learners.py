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

import numpy as np
import pyro
import torch

from ghp_pyro.buffer import Context, ReplayBuffer, task_context
from ghp_pyro.checkpoint import CheckpointError, missing_keys
from ghp_pyro.config import Config
from ghp_pyro.envs.families import Task, TaskFamily
from ghp_pyro.episodes import reseed
from ghp_pyro.inference import Adapter, Trainer
from ghp_pyro.models import Generalist, load_structure
from ghp_pyro.runs import RunError
from ghp_pyro.structure import Structure

SPECIALIST = "specialist"

#: What a fit's checkpoint holds (``loop.fit`` writes it after every episode).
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
    """What a learner brings to one unseen task: a structure to plan with, the task's context,
    and a round of test-time learning on the task's data so far."""

    structure: Structure
    context: Context

    def update(self, data: ReplayBuffer, iterations: int, batch_size: int) -> None: ...

    def posterior(self) -> dict[str, list]: ...


class LatentInference:
    """Infer a fresh test latent, starting at the prior, with the trained nets frozen."""

    def __init__(self, structure: Structure, family: TaskFamily, lr: float,
                 num_particles: int) -> None:
        self.structure = structure
        self.context = Context.test(family)
        self.adapter = Adapter(structure, lr, num_particles)

    def update(self, data: ReplayBuffer, iterations: int, batch_size: int) -> None:
        self.adapter.step(data, iterations, batch_size)

    def posterior(self) -> dict[str, list]:
        """``{site: [mean, std]}`` of the test latents (nothing for a structure without)."""
        if not self.structure.has_latents:
            return {}
        return {site: [loc[0].tolist(), scale[0].tolist()]
                for site, (loc, scale) in self.structure.posterior(test=True).items()}


class FreshModel:
    """Learn a new Generalist on the unseen task's data alone (the Specialist's test time)."""

    def __init__(self, cfg: Config, family: TaskFamily, task: Task, obs_dim: int, act_dim: int,
                 lr: float) -> None:
        pyro.get_param_store().clear()  # the trained specialists are not used here
        self.structure = Generalist(family, [task], obs_dim, act_dim, cfg.model,
                                    name="specialist_test").to(cfg.device)
        self.trainer = Trainer(self.structure, lr, cfg.train.weight_decay,
                               cfg.train.num_particles)
        self.context = task_context(family, [task], task)

    def update(self, data: ReplayBuffer, iterations: int, batch_size: int) -> None:
        self.trainer.fit(data, iterations, batch_size)

    def posterior(self) -> dict[str, list]:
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
        self.trainers = [Trainer(s, t.lr, t.weight_decay, t.num_particles)
                         for s in self.structures]
        self._loaded_optim: list[dict[str, Any]] = [{} for _ in self.trainers]

    def structure_for(self, task: Task) -> Structure:
        """The model that plans on training task ``task``."""
        raise NotImplementedError

    def context_for(self, task: Task) -> Context:
        """``task``'s context in the model that plans on it."""
        raise NotImplementedError

    def train(self, buffer: ReplayBuffer, seed: int) -> dict[str, float]:
        """One training round on all data so far."""
        raise NotImplementedError

    def for_test_task(self, task: Task) -> TestTimeModel:
        """What the run brings to the unseen ``task``, learning at the test learning rate."""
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
        cls = load_structure(cfg.structure)
        super().__init__(cfg, family, tasks, [cls(family, tasks, obs_dim, act_dim, cfg.model)],
                         obs_dim, act_dim)

    def structure_for(self, task: Task) -> Structure:
        return self.structures[0]

    def context_for(self, task: Task) -> Context:
        return task_context(self.family, self.tasks, task)

    def train(self, buffer: ReplayBuffer, seed: int) -> dict[str, float]:
        reseed(seed)
        gen = torch.Generator().manual_seed(seed)
        return {"train_loss": self._fit(self.trainers[0], buffer, self.cfg.train.steps, gen)}

    def for_test_task(self, task: Task) -> TestTimeModel:
        return LatentInference(self.structures[0], self.family, self.test_lr(),
                               self.cfg.train.num_particles)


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

    def train(self, buffer: ReplayBuffer, seed: int) -> dict[str, float]:
        reseed(seed)
        gen = torch.Generator().manual_seed(seed)  # one stream through the tasks, in order
        steps = self.cfg.train.specialist_steps
        steps = self.cfg.train.steps if steps is None else steps
        losses = [self._fit(trainer, buffer.of_task(task), steps, gen)
                  for task, trainer in zip(self.tasks, self.trainers)]
        return {"train_loss": float(np.mean(losses))}

    def for_test_task(self, task: Task) -> TestTimeModel:
        return FreshModel(self.cfg, self.family, task, self.obs_dim, self.act_dim,
                          self.test_lr())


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
