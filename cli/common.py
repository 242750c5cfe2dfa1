"""What every command shares: one-line errors for bad input, the progress bar, ``--threads``."""

from __future__ import annotations

import errno
import sys
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from typing import NoReturn

import click

from ghp_pyro.checkpoint import CheckpointError
from ghp_pyro.config import PRESETS, STRUCTURE_NAMES, ConfigError
from ghp_pyro.envs.families import FAMILIES, TaskError
from ghp_pyro.episodes import Progress
from ghp_pyro.inference import NonFiniteLossError
from ghp_pyro.likelihoods import TargetRangeError
from ghp_pyro.run_dir import RunError
from ghp_pyro.structure_checks import StructureError

#: The library's errors for bad input, one type per concern: a family, task or split; a
#: setting; a checkpoint; a run directory; a user's structure.
USER_ERRORS = (TaskError, ConfigError, CheckpointError, RunError, StructureError,
               TargetRangeError)


#: The options' help and choices, from the library's own lists.
ENV_HELP = ("Task family: " + ", ".join(FAMILIES) + " (or its gym id), an installed one "
            "(`ghp-pyro tasks`), or PATH.py defining FAMILY (PATH.py:NAME for another name).")
PRESET_CHOICE = click.Choice(PRESETS)


class FamilyType(click.ParamType):
    """A task family given by its short name, gym id, installed name or file, passed on as
    what a run's config holds (:attr:`~ghp_pyro.envs.families.TaskFamily.key`: the name, or
    the file's absolute path); an unknown or bad one is one line naming the problem."""

    name = "ENV"

    def convert(self, value, param, ctx) -> str:
        from ghp_pyro.envs.families import get_family

        try:
            return get_family(value).key
        except TaskError as e:
            self.fail(str(e), param, ctx)

    def shell_complete(self, ctx, param, incomplete):
        from click.shell_completion import CompletionItem

        return [CompletionItem(name) for name in FAMILIES if name.startswith(incomplete)]


class DeviceType(click.ParamType):
    """A torch device this machine has: ``cpu``, ``cuda`` or ``cuda:N``."""

    name = "DEVICE"

    def convert(self, value, param, ctx) -> str:
        import torch

        try:
            parsed = torch.device(value)
        except RuntimeError:  # torch's own message lists device types irrelevant here
            self.fail(f"invalid device {value!r}; valid: cpu, cuda, cuda:N", param, ctx)
        if parsed.type not in ("cpu", "cuda"):
            self.fail(f"invalid device {value!r}; valid: cpu, cuda, cuda:N", param, ctx)
        if parsed.type == "cuda" and not torch.cuda.is_available():
            self.fail(f"{value}: CUDA is not available on this machine; valid: cpu", param, ctx)
        count = torch.cuda.device_count() if parsed.type == "cuda" else 0
        if parsed.type == "cuda" and (parsed.index or 0) >= count:
            valid = ", ".join(["cuda"] + [f"cuda:{i}" for i in range(count)])
            self.fail(f"{value}: this machine has {count} CUDA device(s); valid: {valid}",
                      param, ctx)
        return value


ENV = FamilyType()
DEVICE = DeviceType()
#: A count of things (episodes, seeds' runs, members): at least one.
COUNT = click.IntRange(min=1)
#: A seed: a non-negative integer.
SEED = click.IntRange(min=0)
#: A run directory (a path, completed as one; the commands check it, naming what it holds).
RUN_DIR = click.Path()
STRUCTURE_HELP = (", ".join(STRUCTURE_NAMES) + ", or PATH.py defining STRUCTURE = "
                  "YourStructure (a ghp_pyro.structure.Structure subclass).")


class UsageFailure(click.ClickException):
    """A bad input: printed as one line (``Error: ...``), exit code 2."""

    exit_code = 2


class DiskFull(click.ClickException):
    """A full disk (or quota) while writing: one line, exit code :data:`DISK_FULL_EXIT`."""

    exit_code = 1


#: The exit code of a full disk: 1, the code of every failure that is not the input's (a
#: diverged loss, a failed sweep run), the line saying "disk full".
DISK_FULL_EXIT = DiskFull.exit_code

#: OS errors of a place that cannot be used as asked (a read-only file system, a file where a
#: directory should be, no permission): bad input, exit code 2.
BAD_PLACE_ERRNOS = frozenset({errno.EROFS, errno.ENOTDIR, errno.EEXIST, errno.EISDIR,
                              errno.EACCES, errno.EPERM, errno.ENAMETOOLONG})
#: OS errors of a full disk, by what the line calls them: exit code :data:`DISK_FULL_EXIT`.
NO_SPACE_ERRNOS = {errno.ENOSPC: "disk full", errno.EDQUOT: "disk quota exceeded"}


def fail(message: str) -> NoReturn:
    raise UsageFailure(message)


def _where(e: OSError) -> str:
    """The path an OS error names: a temporary file of an atomic write as its directory."""
    name = e.filename
    if name is None or isinstance(name, int):
        return ""
    name = Path(name.decode(errors="replace") if isinstance(name, bytes) else name)
    return f"in {name.parent}" if name.name.endswith(".tmp") else str(name)


def os_failure(e: OSError) -> NoReturn:
    """Raise ``e`` as one line: a bad place (exit code 2) or a full disk (exit code 1);
    any other OS error as it is."""
    where = _where(e)
    reason = e.strerror or type(e).__name__
    if e.errno in NO_SPACE_ERRNOS:
        writing = f" writing {where}" if where else ""
        raise DiskFull(f"{NO_SPACE_ERRNOS[e.errno]} ({reason}){writing}: the files written "
                       "before are kept, a fit's last good checkpoint too; free space and run "
                       "the command again (fit and pearl: with --resume)") from e
    if e.errno in BAD_PLACE_ERRNOS:
        verb = "write" if e.errno == errno.EROFS else "use"
        fail(f"cannot {verb} {where or 'the file'}: {reason}")
    raise e


def exit_interrupted(command: str, run_dir: str | Path, unit: str) -> NoReturn:
    """Ctrl-C in a run that checkpoints each ``unit`` (``fit``, ``pearl``): how to go on, and
    exit code 130."""
    if (Path(run_dir) / "checkpoint.pt").exists():
        click.echo(f"interrupted; the last completed {unit} is saved. Continue with: "
                   f"ghp-pyro {command} --resume --run-dir {run_dir}", err=True)
    else:
        click.echo(f"interrupted before the first {unit} was saved; `ghp-pyro {command} "
                   f"--run-dir {run_dir}` starts it over", err=True)
    sys.exit(130)


def check_cuda(device: str) -> None:
    """A run on ``cuda`` where there is none: one line, before anything is built on it."""
    import torch

    if device == "cuda" and not torch.cuda.is_available():
        fail("device cuda: CUDA is not available here; valid: cpu")


def check_dir(path: str | Path, option: str) -> None:
    """``option path`` must be a directory or able to become one: the first of it and its
    parents that exists must be a directory (not a file), else one line, exit code 2."""
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                fail(f"{option} {path} is a file, not a directory" if p == path else
                     f"{option} {path}: {p} is a file, not a directory")
            return


@contextmanager
def user_errors():
    """Bad input of any layer -> one line, exit code 2; a diverged loss -> exit code 1; an OS
    error of a place that cannot be written (:data:`BAD_PLACE_ERRNOS`) -> one line, exit code
    2; a full disk -> one line, exit code :data:`DISK_FULL_EXIT` (1)."""
    try:
        yield
    except USER_ERRORS as e:
        fail(str(e).splitlines()[0] if str(e) else type(e).__name__)
    except NonFiniteLossError as e:
        raise click.ClickException(f"{e}; the last good checkpoint is kept") from e
    except OSError as e:
        os_failure(e)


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
            try:
                return super().invoke(ctx)
            except KeyboardInterrupt:  # a command that keeps no state to continue from
                click.echo("interrupted; run the command again", err=True)
                sys.exit(130)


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


def announced(progress: Progress, line: str) -> Progress:
    """``progress`` that prints ``line`` on stderr when the work starts, once: after the run's
    inputs (config, checkpoint, run directory) are loaded and checked, so that a bad one is
    the only line printed."""
    said: list[bool] = []

    def start(total: int, done: int, desc: str) -> None:
        if not said:
            said.append(True)
            click.echo(line, err=True)
        progress.start(total, done, desc)

    return Progress(start, progress.advance, progress.close)


def _set_threads(ctx: click.Context, param: click.Parameter, value: int | None) -> int | None:
    """Set torch's threads: the given count, else the cores idle now (at least one)."""
    import torch

    from ghp_pyro.machine import default_threads

    torch.set_num_threads(value if value is not None else default_threads())
    return value


THREADS_HELP = ("Torch CPU threads (default: the cores idle when the command starts, at "
                "least 1: threads competing for cores that other programs hold slow every "
                "step many times over).")

threads_option = click.option(
    "--threads", type=click.IntRange(min=1), default=None, expose_value=False,
    callback=_set_threads, help=THREADS_HELP)
