"""What every command shares: one-line errors for bad input, the progress bar, ``--threads``."""

from __future__ import annotations

import sys
from collections.abc import Callable
from contextlib import contextmanager

import click

from ghp_pyro.checkpoint import CheckpointError
from ghp_pyro.config import PRESETS, STRUCTURE_NAMES, ConfigError
from ghp_pyro.envs.families import FAMILIES, TaskError
from ghp_pyro.episodes import Progress
from ghp_pyro.inference import NonFiniteLossError
from ghp_pyro.runs import RunError
from ghp_pyro.structure import StructureError

#: The library's errors for bad input, one type per concern: a family, task or split; a
#: setting; a checkpoint; a run directory; a user's structure.
USER_ERRORS = (TaskError, ConfigError, CheckpointError, RunError, StructureError)


#: The options' help and choices, from the library's own lists.
ENV_HELP = "Task family: " + ", ".join(FAMILIES) + "."
PRESET_CHOICE = click.Choice(PRESETS)
STRUCTURE_HELP = (", ".join(STRUCTURE_NAMES) + ", or PATH.py defining STRUCTURE = "
                  "YourStructure (a ghp_pyro.structure.Structure subclass).")


class UsageFailure(click.ClickException):
    """A bad input: printed as one line (``Error: ...``), exit code 2."""

    exit_code = 2


def fail(message: str) -> None:
    raise UsageFailure(message)


@contextmanager
def user_errors():
    """Bad input of any layer -> one line, exit code 2; a diverged loss -> exit code 1."""
    try:
        yield
    except USER_ERRORS as e:
        fail(str(e).splitlines()[0] if str(e) else type(e).__name__)
    except NonFiniteLossError as e:
        raise click.ClickException(f"{e}; the last good checkpoint is kept") from e


class OneLineErrorGroup(click.Group):
    """A command group whose usage errors (an unknown option or command, a value outside its
    type or range), its own or any nested command's, are one line naming the command, like
    every other bad input here, instead of click's usage block. Asking for no subcommand still
    prints the help."""

    def make_context(self, *args, **kwargs) -> click.Context:
        with _one_line_usage_errors():
            return super().make_context(*args, **kwargs)

    def invoke(self, ctx: click.Context):
        with _one_line_usage_errors():
            return super().invoke(ctx)


@contextmanager
def _one_line_usage_errors():
    try:
        yield
    except click.exceptions.NoArgsIsHelpError:
        raise
    except click.UsageError as e:
        where = f"{e.ctx.command_path}: " if e.ctx is not None else ""
        hint = f" (see '{e.ctx.command_path} --help')" if e.ctx is not None else ""
        raise UsageFailure(f"{where}{' '.join(e.format_message().split())}{hint}") from None


def _phase_and_return(line: dict) -> str:
    return f"{line['phase']} return {line['return']:.2f}"


def oracle_part(fraction: float | None) -> str:
    """``", oracle fraction F"`` for a summary line, or nothing where there is no oracle (the
    Ant families, or cartpole episodes too short to score)."""
    return "" if fraction is None else f", oracle fraction {fraction}"


def progress_bar(quiet: bool, unit: str = "episode",
                 postfix: Callable[[dict], str] = _phase_and_return) -> Progress:
    """A tqdm bar with an ETA on stderr (nothing with ``quiet``), fed by the library's
    :class:`~ghp_pyro.episodes.Progress` callbacks; ``postfix`` formats each line it advances
    on."""
    if quiet:
        return Progress()
    from tqdm.auto import tqdm

    state: dict = {}

    def start(total: int, done: int, desc: str) -> None:
        state["bar"] = tqdm(total=total, initial=done, desc=desc, unit=unit,
                            dynamic_ncols=True, file=sys.stderr)

    def advance(line: dict) -> None:
        state["bar"].set_postfix_str(postfix(line))
        state["bar"].update(1)

    def close() -> None:
        if "bar" in state:
            state.pop("bar").close()

    return Progress(start, advance, close)


def _set_threads(ctx: click.Context, param: click.Parameter, value: int | None) -> None:
    if value is not None:
        import torch

        torch.set_num_threads(value)


threads_option = click.option(
    "--threads", type=click.IntRange(min=1), default=None, expose_value=False,
    callback=_set_threads,
    help="Torch CPU threads (default: torch's, one per core). Use 1 on a machine busy with "
         "other work: threads competing for busy cores slow every step many times over.")
