"""Task families from a user's file or an installed package, checked before any work.

A family is a :class:`~ghp_pyro.envs.families.TaskFamily`, declared as the package's own are:

- in a Python file, as its ``FAMILY`` (``--env path/to/family.py``) or any other name
  (``--env path/to/family.py:NAME``); the run keeps a copy of the file with its SHA-256
  (``family/`` in the run directory), so that ``adapt``, ``evaluate``, ``plot`` and
  ``--resume`` work from the run directory alone;
- in an installed package, through the entry-point group ``ghp_pyro.families``
  (``name = "package.module:FAMILY"``), listed by ``ghp-pyro tasks``.

:func:`check_family` runs before anything is written: a file that does not import, holds no
family, names a factor its env does not accept, declares splits it cannot fill, or whose env's
spaces are not ``Box``, is one :class:`~ghp_pyro.envs.families.TaskError` line.
"""

from __future__ import annotations

import hashlib
import importlib.util
import sys
from functools import cache
from importlib.metadata import entry_points
from pathlib import Path

import gymnasium as gym

from ghp_pyro.envs.families import FINDERS, SPLITS, FamilyFinder, TaskError, TaskFamily

#: The entry-point group through which a package adds families.
ENTRY_POINT_GROUP = "ghp_pyro.families"
#: The name a family file's family has unless ``path.py:NAME`` names another.
DEFAULT_ATTRIBUTE = "FAMILY"


def is_family_file(spec: str) -> bool:
    """Whether ``spec`` names a family file (``path.py`` or ``path.py:NAME``)."""
    return str(spec).endswith(".py") or ".py:" in str(spec)


def split_spec(spec: str) -> tuple[Path, str]:
    """``path.py[:NAME]`` -> the file (absolute) and the attribute holding its family."""
    path, sep, attribute = str(spec).partition(".py:")
    file = Path(path + ".py" if sep else spec).expanduser().resolve()
    return file, attribute if sep else DEFAULT_ATTRIBUTE


def canonical_spec(spec: str) -> str:
    """A family file's spec as a run's config keeps it: its absolute path, and ``:NAME``
    where the family is not ``FAMILY``."""
    file, attribute = split_spec(spec)
    return str(file) if attribute == DEFAULT_ATTRIBUTE else f"{file}:{attribute}"


def load_family_file(spec: str) -> TaskFamily:
    """The family ``spec`` names, its file imported once per content (a file edited between
    calls is imported anew), checked by :func:`check_family`.

    :raises TaskError: one line naming the problem.
    """
    file, attribute = split_spec(spec)
    if not file.is_file():
        raise TaskError(f"family file {file} does not exist")
    digest = hashlib.sha256(file.read_bytes()).hexdigest()
    return _load(str(file), attribute, digest)


@cache
def _load(file: str, attribute: str, digest: str) -> TaskFamily:
    module_name = f"ghp_pyro_user_family_{digest[:16]}"
    spec = importlib.util.spec_from_file_location(module_name, file)
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module  # dataclasses and pickling look modules up by name
    try:
        spec.loader.exec_module(module)
    except Exception as e:  # the user's code: any error is the file's, said in one line
        del sys.modules[module_name]
        first = str(e).splitlines()[0] if str(e) else ""
        raise TaskError(f"family file {file} does not import: {type(e).__name__}"
                        f"{': ' + first if first else ''}") from e
    family = getattr(module, attribute, None)
    if not isinstance(family, TaskFamily):
        found = [n for n, v in vars(module).items() if isinstance(v, TaskFamily)]
        hint = f"; it defines {', '.join(found)} (use {file}:{found[0]})" if found else ""
        raise TaskError(f"family file {file} has no TaskFamily named {attribute}{hint}")
    source = str(file) if attribute == DEFAULT_ATTRIBUTE else f"{file}:{attribute}"
    family = _with_source(family, source)
    check_family(family, where=f"family file {file}")
    return family


def _with_source(family: TaskFamily, source: str) -> TaskFamily:
    import dataclasses

    return dataclasses.replace(family, source=source)


def all_families() -> list[TaskFamily]:
    """The package's families, then those installed through :data:`ENTRY_POINT_GROUP`."""
    from ghp_pyro.envs.families import FAMILIES

    return [*FAMILIES.values(), *(load_installed(name) for name in installed_families())]


def installed_families() -> dict[str, str]:
    """The families installed through :data:`ENTRY_POINT_GROUP`: name -> ``module:attr``."""
    return {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}


@cache
def load_installed(name: str) -> TaskFamily:
    """The installed family of the entry point ``name``, checked (:func:`check_family`)."""
    (point,) = [ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name == name]
    try:
        family = point.load()
    except Exception as e:
        raise TaskError(f"the family {name} ({point.value}) does not import: "
                        f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
                        ) from e
    if not isinstance(family, TaskFamily):
        raise TaskError(f"the entry point {name} ({point.value}) is not a TaskFamily")
    if family.name != name:
        raise TaskError(f"the entry point {name} ({point.value}) holds the family "
                        f"{family.name!r}: an entry point is named as its family")
    check_family(family, where=f"the family {name}")
    return family


class _UserFamilies(FamilyFinder):
    """:func:`~ghp_pyro.envs.families.get_family`'s way to files and installed packages."""

    def find(self, name: str) -> TaskFamily | None:
        if is_family_file(name):
            return load_family_file(name)
        if name in installed_families():
            return load_installed(name)
        return None

    def names(self) -> list[str]:
        return list(installed_families())


FINDERS.append(_UserFamilies())


def check_family(family: TaskFamily, where: str | None = None) -> None:
    """What a family must be before any work: envs that accept each factor (one env made per
    value of every factor, from the tasks of its splits), ``Box`` observation and action
    spaces of one shape across tasks, and splits it can fill (a ``train`` split covering every
    seen value, as many ``weak`` tasks as it declares, a ``holdout`` task per held-out value).

    :raises TaskError: one line, beginning with ``where`` (default: the family's name).
    """
    where = where or family.name
    if family.gym_id is None and family.make_task_env is None:
        raise TaskError(f"{where}: {family.name} has neither a gym_id nor a make_task_env")
    for f in family.factors:
        held = [v for v in f.holdout if v not in f.values]
        if held:
            raise TaskError(f"{where}: factor {f.name}'s holdout {held} is not among its "
                            f"values {list(f.values)}")
        if not f.seen_values:
            raise TaskError(f"{where}: factor {f.name} has no value to train on")
    splits = family.splits()
    seen = {f.name: set(f.seen_values) for f in family.factors}
    covered = {f.name: {t[f.name] for t in splits["train"]} for f in family.factors}
    if len(splits["train"]) < family.num_train or any(covered[n] != seen[n] for n in seen):
        raise TaskError(f"{where}: cannot fill the train split: {family.num_train} tasks "
                        f"asked, {len(splits['train'])} possible covering every seen value")
    if len(splits["weak"]) < family.num_weak:
        raise TaskError(f"{where}: cannot fill the weak split: {family.num_weak} tasks asked, "
                        f"{len(splits['weak'])} unseen combinations of seen values left")
    if any(f.holdout for f in family.factors) and not splits["holdout"]:
        raise TaskError(f"{where}: cannot fill the holdout split")
    _check_envs(family, splits, where)


def _check_envs(family: TaskFamily, splits: dict, where: str) -> None:
    """One env per value of every factor: made without error, with ``Box`` spaces of the
    first's shapes."""
    tasks = [t for split in SPLITS for t in splits[split]]
    chosen = {}
    for f in family.factors:  # a task for each value the splits use
        for t in tasks:
            chosen.setdefault((f.name, t[f.name]), t)
    shapes = None
    for task in dict.fromkeys(chosen.values()):
        try:
            env = family.make_env(task)
        except Exception as e:  # a keyword the env does not take, a bad attribute, ...
            raise TaskError(f"{where}: its env does not take the task {task}: "
                            f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
                            ) from e
        try:
            spaces = (env.observation_space, env.action_space)
            for what, space in zip(("observation", "action"), spaces):
                if not isinstance(space, gym.spaces.Box):
                    raise TaskError(f"{where}: its env's {what} space is "
                                    f"{type(space).__name__}, not Box (a GHP-MDP models "
                                    "real-valued states and actions)")
            got = tuple(s.shape for s in spaces)
            if shapes is not None and got != shapes:
                raise TaskError(f"{where}: the task {task}'s spaces have shapes {got}, the "
                                f"first task's {shapes}; valid: one shape for every task")
            shapes = got
        finally:
            env.close()
