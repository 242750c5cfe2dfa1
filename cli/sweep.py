"""``ghp-pyro sweep``: every (structure, seed) fit and evaluation as Ray tasks, see
:mod:`ghp_pyro.sweep`.

Ray is imported only when runs are dispatched, so the CLI works without it installed and a
finished sweep's report is rebuilt without it.
"""

from __future__ import annotations

import sys

import click

from ghp_pyro.cli.common import (
    COUNT,
    ENV,
    ENV_HELP,
    PRESET_CHOICE,
    check_dir,
    fail,
    user_errors,
)
from ghp_pyro.config import STRUCTURE_NAMES

STRUCTURES = ",".join(STRUCTURE_NAMES)


@click.command(short_help="Fit and evaluate every structure with every seed, in parallel.",
               context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--env", "env_name", type=ENV, default=None,
              help=ENV_HELP + " Default: the --config file's env, else cartpole-swingup.")
@click.option("--structures", default=STRUCTURES, show_default=True,
              help="Comma-separated structures: joint, structured, generalist, specialist, "
                   "or PATH.py files defining STRUCTURE.")
@click.option("--seeds", default="0-4", show_default=True,
              help="Run seeds: a range (0-4), a list (0,2,5) or both (0-2,7).")
@click.option("--preset", "preset_name", default=None,
              type=PRESET_CHOICE,
              help="smoke: seconds (tests); cpu: laptop scale; paper: the paper's sizes. "
                   "Default: the --config file's preset, else cpu.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="YAML file overriding any value of the preset, for every run.")
@click.option("--root", default="runs/sweep", show_default=True,
              type=click.Path(file_okay=False),
              help="Where the run directories (<env>_<structure>_seed<seed>), plots, "
                   "sweep.json and sweep.md go.")
@click.option("--address", default=None,
              help="An existing Ray cluster (auto, HOST:6379 or ray://HOST:10001); its nodes "
                   "need ghp-pyro installed and --root on a shared filesystem. "
                   "Default: start a local Ray instance.")
@click.option("--num-cpus", type=COUNT, default=None,
              help="CPUs of the local Ray instance, i.e. runs at once (default: all cores).")
@click.option("--threads-per-run", "threads", type=COUNT, default=1, show_default=True,
              help="Torch threads (and Ray CPUs) per run.")
@click.option("--quiet", is_flag=True,
              help="No progress bar, no line per finished run, no worker output.")
def sweep(env_name, structures, seeds, preset_name, config_file, root, address, num_cpus,
          threads, quiet):
    """Fit and evaluate every structure with every seed, in parallel on Ray; then plot and
    tabulate.

    Each run is `ghp-pyro fit` then `ghp-pyro evaluate` in its own run directory under --root.
    Run the same command again to continue a stopped sweep: finished runs are kept, a run
    with a checkpoint resumes from it, a fitted run is only evaluated. A progress bar counts
    the episodes (training and test) that the runs have played. Ends with learning and
    adaptation plots and a table (mean and 95% t-interval over seeds) printed and
    written to sweep.json and sweep.md. A failed run stops no other; the exit code is 1 when
    any failed.
    """
    from ghp_pyro import sweep as sw
    from ghp_pyro.sweep_report import finish_sweep, markdown_table

    if threads < 1:
        fail(f"--threads-per-run {threads}: must be at least 1")
    if address and num_cpus is not None:
        fail("--num-cpus sizes a local Ray instance; with --address the cluster's CPUs are used")
    check_dir(root, "--root")
    with user_errors():
        plan = sw.plan_sweep(env_name, sw.parse_structures(structures), sw.parse_seeds(seeds),
                             preset_name, root, config_file)
    todo = [p for p in plan if p.action != sw.SKIP]
    if todo:  # a finished sweep's report is rebuilt without Ray
        try:
            import ray  # noqa: F401
        except ImportError:
            fail(sw.RAY_MISSING)
    counts = [(sum(p.action == a for p in plan), label) for a, label in (
        (sw.SKIP, "finished"), (sw.FIT, "to fit"), (sw.RESUME, "to resume"),
        (sw.EVALUATE, "to evaluate"))]
    where = f" on {address or 'a local Ray instance'}" if todo else ""
    first = plan[0].cfg
    click.echo(f"sweep of {len(plan)} runs ({first.env}, {first.preset} preset) -> {root}: "
               + ", ".join(f"{n} {label}" for n, label in counts if n) + where, err=True)

    bar = None if quiet else _EpisodeBar()

    def report(result, done, total):
        if quiet:
            return
        p = result.run
        what = {"fit": "fit+evaluate", "resume": "resumed+evaluate",
                "evaluate": "evaluate"}.get(result.action, result.action)
        if result.error is None:
            bar.write(f"[{done}/{total}] {p.label} seed {p.seed}: {what} in "
                      f"{result.wall_s:.0f} s")
        else:
            bar.write(f"[{done}/{total}] FAILED {p.label} seed {p.seed}: {result.error}")

    try:
        with user_errors():
            results = sw.run_sweep(plan, address, num_cpus, threads, report, quiet,
                                   on_progress=bar)
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        click.echo("interrupted; finished runs and checkpoints are kept. Continue with the "
                   "same command.", err=True)
        sys.exit(130)
    if bar is not None:
        bar.close()
    with user_errors():  # an unwritable or full --root: one line (the runs are kept)
        outcome = finish_sweep(plan, results, root)
    click.echo(markdown_table(outcome.report))
    for path in outcome.files:
        click.echo(f"wrote {path}", err=True)
    if outcome.plot_error:
        click.echo(f"plots failed: {outcome.plot_error}", err=True)
    failed = [x for x in outcome.report["runs"] if x["status"] == "failed"]
    for x in failed:
        click.echo(f"failed: {x['structure']} seed {x['seed']} ({x['run_dir']}): {x['error']}",
                   err=True)
    if failed:
        raise click.ClickException(f"{len(failed)} of {len(plan)} runs failed; run the same "
                                   "command again to retry them")
    if outcome.plot_error:
        raise click.ClickException(f"the plots failed: {outcome.plot_error}")


class _EpisodeBar:
    """The sweep's progress: a tqdm bar (with an ETA) of the episodes its runs have played,
    training and test, out of all they will play; the lines of finished runs print above it."""

    def __init__(self) -> None:
        self._bar = None

    def __call__(self, played: int, planned: int) -> None:
        if self._bar is None:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=planned, initial=played, desc="sweep", unit="episode",
                             dynamic_ncols=True, file=sys.stderr)
        self._bar.n = played  # set, not added: a resumed round rewrites its lines
        self._bar.refresh()

    def write(self, line: str) -> None:
        if self._bar is None:
            click.echo(line, err=True)
        else:
            self._bar.write(line, file=sys.stderr)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
