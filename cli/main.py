"""``ghp-pyro``: the command line. Each command parses its options, calls the library, prints."""

from __future__ import annotations

import json
import sys

import click

from ghp_pyro.envs.families import FAMILIES, TaskError, get_family


class UsageFailure(click.UsageError):
    """A bad input: printed as one line, exit code 2."""


def fail(message: str) -> None:
    raise UsageFailure(message)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="ghp-pyro")
def main() -> None:
    """Generalized Hidden Parameter MDPs in Pyro (Perez, Such, Karaletsos, AAAI 2020).

    Train one model across a family of related tasks, with latent variables for the hidden
    parameters of each task, and adapt to a new task by inference alone.
    """


ENV_HELP = "Task family: " + ", ".join(FAMILIES) + "."


@main.command()
@click.option("--env", "env_name", default=None, help=ENV_HELP + " Default: all.")
@click.option("--split-seed", default=0, show_default=True, help="Seed of the task splits.")
@click.option("--json", "as_json", is_flag=True, help="Print JSON (a list of families).")
def tasks(env_name: str | None, split_seed: int, as_json: bool) -> None:
    """List task families, their factors of variation and their splits."""
    try:
        families = [get_family(env_name)] if env_name else list(FAMILIES.values())
    except TaskError as e:
        fail(str(e))
    described = [f.describe(split_seed) for f in families]
    if as_json:
        click.echo(json.dumps(described, indent=2))
        return
    for d in described:
        click.echo(f"{d['name']}  ({d['gym_id']})")
        for f in d["factors"]:
            held = f"  holdout: {', '.join(map(str, f['holdout']))}" if f["holdout"] else ""
            click.echo(
                f"  factor {f['name']}: {', '.join(map(str, f['values']))}"
                f"  [affects {', '.join(f['affects'])}]{held}"
            )
        for split, ts in d["splits"].items():
            click.echo(f"  {split} ({len(ts)}): {'; '.join(ts)}")
        click.echo()


if __name__ == "__main__":
    sys.exit(main())
