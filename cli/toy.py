"""``ghp-pyro toy``: the paper's didactic example (Figure 2), see :mod:`ghp_pyro.toy`.

Each option sets the :class:`~ghp_pyro.toy.ToyConfig` field of its name, and its default is
that field's, read from the library: the main CLI group imports every command with the task
families (hence torch), so importing :mod:`ghp_pyro.toy` here costs nothing more, and the
help cannot drift from the settings that run.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import click

from ghp_pyro.cli.common import check_dir, os_failure
from ghp_pyro.config import ConfigError
from ghp_pyro.toy import FACTORS, ToyConfig, run_toy

_DEFAULT = ToyConfig()
_MOVE = _DEFAULT.move_episode


def _setting(name: str, help: str) -> Callable:
    """Option ``--<name>`` (dashes for underscores) of the field ``name``, its default the
    field's default (its type follows)."""
    return click.option(f"--{name.replace('_', '-')}", name, default=getattr(_DEFAULT, name),
                        show_default=True, help=help)


@click.command(
    short_help="The didactic example: infer the cartpole's hidden parameters.",
    context_settings={"help_option_names": ["-h", "--help"]},
    help="Infer the cartpole's hidden parameters (action scale, pole length, goal) from the "
    "known dynamics and reward, and control by CEM under the posterior; the goal moves in "
    f"episode {_MOVE}. Writes toy.json and toy.png under --out.",
)
@click.option("--out", "out_dir", default="runs/toy", show_default=True,
              type=click.Path(file_okay=False), help="Directory for toy.json and toy.png.")
@_setting("episodes", f"Episodes per task (1: random; the goal moves in episode {_MOVE}).")
@_setting("seed", "Seed of every random draw.")
@_setting("steps", "Steps per planned episode.")
@_setting("random_steps", "Steps of the random episode 1.")
@_setting("population", "CEM candidates.")
@_setting("particles", "Posterior samples (particles) per candidate.")
@_setting("horizon", "Planning horizon.")
@_setting("svi_steps", "SVI steps per episode.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def toy(out_dir: str, quiet: bool, **settings: int) -> None:
    try:
        config = ToyConfig(**settings)
    except ConfigError as e:  # "svi_steps must be ..." -> "--svi-steps must be ...", the flag
        field, _, rest = str(e).splitlines()[0].partition(" ")
        raise click.UsageError(f"--{field.replace('_', '-')} {rest}") from None
    check_dir(out_dir, "--out")  # before the computation, not after it
    try:
        result = run_toy(config, progress=not quiet, out=Path(out_dir))
    except ConfigError as e:  # a diverged SVI: not the user's input
        raise click.ClickException(str(e).splitlines()[0]) from None
    except OSError as e:  # a read-only file system, a full disk: one line
        os_failure(e)
    for task in result["tasks"]:
        rows = task["episodes"]
        first = rows[1]
        params = "  ".join(
            f"{k} {first[k]['mean']:.3f}±{first[k]['std']:.1e} (true {first[k]['true']:g})"
            for k in FACTORS
        )
        dists = " ".join(f"{r['distance']:.2f}" for r in rows[1:])
        click.echo(f"pole {task['pole_length']}: after episode 1: {params}")
        click.echo(f"  distance per episode (m): {dists}")
    click.echo(f"wrote {Path(out_dir) / 'toy.json'} and {Path(out_dir) / 'toy.png'}"
               f" in {result['wall_s']:.0f} s")
