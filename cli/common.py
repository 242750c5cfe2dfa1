"""What every command shares: one-line usage errors, the progress bar, ``--threads``."""

from __future__ import annotations

import sys
from collections.abc import Callable
from contextlib import contextmanager
from typing import TYPE_CHECKING

import click

if TYPE_CHECKING:
    from ghp_pyro.loop import Progress


class UsageFailure(click.ClickException):
    """A bad input: printed as one line (``Error: ...``), exit code 2."""

    exit_code = 2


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
    :class:`~ghp_pyro.loop.Progress` callbacks; ``postfix`` formats each line it advances on."""
    from ghp_pyro.loop import Progress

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
