"""``ghp-pyro``: the command line. Each command parses its options, calls the library, prints."""

from __future__ import annotations

import dataclasses
import json
import sys
from contextlib import contextmanager
from pathlib import Path

import click

from ghp_pyro.cli.bench import bench
from ghp_pyro.cli.common import (
    COUNT,
    ENV,
    ENV_HELP,
    PRESET_CHOICE,
    RUN_DIR,
    SEED,
    STRUCTURE_HELP,
    THREADS_HELP,
    OneLineErrorGroup,
    announced,
    check_cuda,
    check_dir,
    exit_interrupted,
    fail,
    oracle_part,
    progress_bar,
    threads_option,
    user_errors,
)
from ghp_pyro.cli.pearl import pearl
from ghp_pyro.cli.sweep import sweep
from ghp_pyro.cli.toy import toy
from ghp_pyro.config import DETECTORS, DEVICES, ON_CHANGE
from ghp_pyro.envs.families import get_family
from ghp_pyro.envs.user_families import all_families


@click.group(cls=OneLineErrorGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="ghp-pyro")
def main() -> None:
    """Generalized Hidden Parameter MDPs in Pyro (Perez, Such, Karaletsos, AAAI 2020).

    Train one model across a family of related tasks, with latent variables for the hidden
    parameters of each task, and adapt to a new task by inference alone.
    """


@main.command(short_help="List the task families, their factors and their splits.")
@click.option("--env", "env_name", type=ENV, default=None, help=ENV_HELP + " Default: all.")
@click.option("--split-seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the task splits.")
@click.option("--json", "as_json", is_flag=True, help="Print JSON (a list of families).")
def tasks(env_name: str | None, split_seed: int, as_json: bool) -> None:
    """List task families, their factors of variation and their splits."""
    with user_errors():
        families = [get_family(env_name)] if env_name else all_families()
    described = [f.describe(split_seed) for f in families]
    if as_json:
        click.echo(json.dumps(described, indent=2))
        return
    for d in described:
        click.echo(f"{d['name']}  ({d['gym_id'] or d['source'] or 'made by its make_task_env'})")
        for f in d["factors"]:
            held = f"  holdout: {', '.join(map(str, f['holdout']))}" if f["holdout"] else ""
            wide = (f"  wide only: {', '.join(map(str, f['wide_extra']))}"
                    if f["wide_extra"] else "")
            click.echo(
                f"  factor {f['name']}: {', '.join(map(str, f['values']))}"
                f"  [affects {', '.join(f['affects'])}]{held}{wide}"
            )
        for split, ts in d["splits"].items():
            click.echo(f"  {split} ({len(ts)}): {'; '.join(ts)}")
        click.echo()


@contextmanager
def _unfinished_on_interrupt(command: str):
    """Ctrl-C: one line and exit code 130 (the adaptation is left without its summary, so that
    plots and claims leave it out), not click's ``Aborted!``."""
    try:
        yield
    except KeyboardInterrupt:
        click.echo(f"interrupted; the adaptation that was running did not finish and is left "
                   f"out of plots; run `ghp-pyro {command}` again", err=True)
        sys.exit(130)


def _latest_run(run_dir: str | None) -> Path:
    if run_dir:
        return Path(run_dir)
    latest = Path("runs") / "latest"
    if not latest.exists():
        fail("no run given and no runs/latest; pass --run-dir or run `ghp-pyro fit` first")
    return latest.resolve()


@main.command(short_help="Train a GHP-MDP on a family's training tasks (Algorithm 1).")
@click.option("--env", "env_name", type=ENV, default=None,
              help=ENV_HELP + " Default: the --config file's env, else cartpole-swingup.")
@click.option("--structure", default=None, help=STRUCTURE_HELP + " Default: structured.")
@click.option("--preset", "preset_name", default=None,
              type=PRESET_CHOICE,
              help="smoke: seconds (tests); cpu: laptop scale; paper: the paper's sizes (GPU). "
                   "Default: the --config file's preset, else cpu.")
@click.option("--seed", type=SEED, default=None, help="Run seed (default 0).")
@click.option("--run-dir", type=RUN_DIR, default=None,
              help="Run directory (default: runs/<env>_<structure>_seed<seed>).")
@click.option("--device", type=click.Choice(DEVICES), default=None,
              help="Where nets train and plan (default cpu).")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="YAML file overriding any value of the preset (see `ghp-pyro config`).")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="Override one setting of the preset (and of --config), e.g. --set "
                   "loop.rounds=2 --set model.dynamics_hidden=[64,64]; repeatable, checked "
                   "as a YAML file's values are.")
@click.option("--resume", is_flag=True,
              help="Continue the run in --run-dir from its last completed round.")
@click.option("--tensorboard", is_flag=True, help="Also write TensorBoard scalars.")
@click.option("--threads", type=click.IntRange(min=1), default=None,
              help=THREADS_HELP + " Recorded in the run's config.yaml; --resume reuses it "
                   "unless given.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def fit(env_name, structure, preset_name, seed, run_dir, device, config_file, sets, resume,
        tensorboard, threads, quiet):
    """Train a GHP-MDP on the training tasks of a family (the paper's Algorithm 1).

    Random-policy data on every training task first, then rounds of: train nets and guide on
    all data so far, one MPC episode per training task. The run directory gets config.yaml,
    metrics.jsonl, a checkpoint after every round and summary.json. A round's episodes run
    in lockstep (one planning step plans every task); a fit killed mid-round reruns that round
    on --resume.
    """
    from ghp_pyro import loop
    from ghp_pyro.config import check_structure_name, parse_sets, resolve
    from ghp_pyro.run_dir import RunDir, default_run_dir, run_family

    with user_errors():
        if structure:
            check_structure_name(structure)
        if resume:
            if not run_dir:  # the default directory of the given env, structure and seed
                run_dir = str(default_run_dir(resolve(
                    env_name, preset_name, None, structure=structure, seed=seed)))
            given = {"structure": structure, "seed": seed, "device": device,
                     "preset": preset_name}
            if sets:
                fail("--resume continues a run with its own config.yaml; drop --set")
            cfg = loop.resume_config(run_dir, given, get_family(env_name) if env_name else None,
                                     config_file)
            family = run_family(RunDir(run_dir), cfg.env)  # a family file's copy in the run
            check_cuda(cfg.device)
            if loop.interrupted_before_first_round(run_dir):
                click.echo(f"{run_dir} holds no checkpoint (interrupted before its first "
                           "round was saved): starting it over", err=True)
                resume = False
        else:
            cfg = resolve(env_name, preset_name, config_file, parse_sets(sets),
                          structure=structure, seed=seed, device=device)
            if cfg.structure.endswith(".py"):  # from the flag or the file: loads from anywhere
                path = str(Path(cfg.structure).expanduser().resolve())
                cfg = dataclasses.replace(cfg, structure=path)
            check_cuda(cfg.device)  # before the structure is built on it
            from ghp_pyro.learners import check_builds

            # a structure that cannot be built: one line, nothing written
            family = get_family(cfg.env)
            check_builds(cfg, family)
            run_dir = run_dir or str(default_run_dir(cfg))
            check_dir(run_dir, "--run-dir")
            if loop.interrupted_before_first_round(run_dir):
                click.echo(f"{run_dir} holds no checkpoint (interrupted before its first "
                           "round was saved): starting it over", err=True)
            loop.check_new_run_dir(run_dir)
        if threads is not None or cfg.threads is None:  # given, else the run's own count
            from ghp_pyro.machine import default_threads

            cfg = dataclasses.replace(cfg, threads=threads or default_threads())
        banner = (f"fit {cfg.structure} on {cfg.env} ({cfg.preset} preset, seed {cfg.seed}, "
                  f"{cfg.threads} thread{'s' if cfg.threads > 1 else ''}) -> {run_dir}")
        try:
            summary = loop.fit(cfg, family, run_dir, resume=resume,
                               progress=announced(progress_bar(quiet), banner),
                               tensorboard=tensorboard)
        except KeyboardInterrupt:
            exit_interrupted("fit", run_dir, "round")
    train = summary["train"]
    click.echo(f"done in {summary['wall_s']:.0f} s, {summary['total_steps']} steps; "
               f"last round: return {train['return']}{oracle_part(train['oracle_fraction'])}")


@main.command(short_help="Adapt to unseen tasks by inference alone, nets frozen.")
@click.option("--run-dir", type=RUN_DIR, default=None,
              help="A fit's (or pearl's) run directory (default: runs/latest).")
@click.option("--task", "split", default="holdout", show_default=True,
              help="A split (holdout, weak, train, wide, validation) or one task as "
                   "factor=value,...")
@click.option("--episodes", type=COUNT, default=None,
              help="Episodes per task (default: the config's adapt.episodes).")
@click.option("--device", type=click.Choice(DEVICES), default=None,
              help="Where to plan and adapt (default: the run's device, e.g. cpu for a "
                   "run trained on cuda evaluated on a laptop).")
@threads_option
@click.option("--quiet", is_flag=True, help="No progress bar.")
@click.option("--switch", "switches", multiple=True, metavar="[EPISODE@]STEP:CHANGES",
              help="Change the test tasks during their episodes: after STEP steps of every "
                   "episode (or of episode EPISODE, counted from 1) the named factors take "
                   "new values, the others keep theirs, e.g. 2@50:goal_x=1.0. Repeatable.")
@click.option("--on-change", type=click.Choice(ON_CHANGE), default=None,
              help="What adaptation does about a change it detects: continue (as without "
                   "one), reset (every test latent back to its prior) or factor (the "
                   "suspected factors' latents alone), then adapt on the data since. "
                   "Default: the config's adapt.on_change (continue).")
@click.option("--detector", type=click.Choice(DETECTORS), default=None,
              help="How a change is detected, with --switch or --on-change: nll (a net's "
                   "latest window explained worse than the data since the last change) or "
                   "cusum (a CUSUM of the log Bayes factor of a factor's latent drawn afresh "
                   "from its prior). Default: the config's adapt.detector (cusum).")
@click.option("--change-threshold", type=click.FloatRange(min=0, min_open=True), default=None,
              help="The detector's threshold, with --switch or --on-change: nll, the standard "
                   "errors by which a net's latest window must be explained worse (default: "
                   "adapt.change_threshold, 5); cusum, the nats a factor's cumulative log "
                   "Bayes factor must pass (default: adapt.cusum_threshold, 750, or 200 in the "
                   "cartpole cpu preset; it looks from a task's adapt.cusum_from_episode, 2).")
@click.option("--cusum-drift", type=click.FloatRange(min=0), default=None,
              help="cusum: nats per transition taken off each look's log Bayes factor "
                   "before it is summed (Page's reference value; default: adapt.cusum_drift, "
                   "0, or 20 in the cartpole cpu preset).")
@click.option("--cusum-from-episode", type=click.IntRange(min=1), default=None,
              help="cusum: the episode of a task (from 1) from which the detector looks "
                   "(default: adapt.cusum_from_episode, 2: in the first, the posterior is "
                   "still leaving the prior).")
def adapt(run_dir, split, episodes, device, quiet, switches, on_change, detector,
          change_threshold, cusum_drift, cusum_from_episode):
    """Test-time inference on unseen tasks, with the nets frozen (the paper's protocol).

    Fresh test-task latents start at the prior; every adapt.every steps, adapt.iterations SVI
    iterations at adapt.lr_multiplier times the training learning rate on the task's data so
    far, planning with the done penalty adapt.done_penalty (the run's config; the paper's
    values are the default: 10, 100, 5x and -100; the cartpole cpu preset adapts every
    5 steps at 50x). Writes adapt/<split>/metrics.jsonl and
    summary.json in the run directory; with --switch or --on-change,
    adapt/<split>_<schedule>/, with posterior_trace.png (the switch marked).
    """
    from ghp_pyro.latent_plots import about_run, plot_switch_traces
    from ghp_pyro.saved_runs import load_run
    from ghp_pyro.switching import schedule_for

    with user_errors(), _unfinished_on_interrupt("adapt"):
        run = load_run(_latest_run(run_dir), device)
        schedule = schedule_for(run.cfg, run.family, switches, on_change, change_threshold,
                                detector, cusum_drift, cusum_from_episode)
        summary = run.adapt(split, episodes, progress_bar(quiet), schedule=schedule)
        if "schedule" in summary:  # the posterior's way through each switched episode
            out = run.adaptation_dir(split, schedule)
            plot_switch_traces(run.rd.read_metrics(out / "metrics.jsonl"), run.cfg.adapt.every,
                               out / "posterior_trace.png", about=f"{about_run(run)}, {split}")
    click.echo(f"{split}: return {summary['return']}, first episode "
               f"{summary['first_episode_return']}{oracle_part(summary['oracle_fraction'])}")
    if "schedule" in summary:
        s = summary["schedule"]
        if s["switched_episodes"]:
            click.echo(f"  after the switch: return {s['return_after_switch']} (before "
                       f"{s['return_before_switch']}), {s['recovery_steps']} steps to recover "
                       f"({s['recovered']} of {s['switched_episodes']} episodes recovered)")
        click.echo(f"  changes detected: {s['true_detections']} after a switch, "
                   f"{s['false_detections']} false ({s['on_change']})")


@main.command(short_help="Weak and strong generalization: adapt on weak and holdout.")
@click.option("--run-dir", type=RUN_DIR, default=None,
              help="A fit's (or pearl's) run directory (default: runs/latest).")
@click.option("--episodes", type=COUNT, default=None,
              help="Episodes per task (default: the config's adapt.eval_episodes: 5 for "
                   "cartpole at the cpu preset).")
@click.option("--device", type=click.Choice(DEVICES), default=None,
              help="Where to plan and adapt (default: the run's device, e.g. cpu for a "
                   "run trained on cuda evaluated on a laptop).")
@threads_option
@click.option("--quiet", is_flag=True, help="No progress bar.")
def evaluate(run_dir, episodes, device, quiet):
    """Weak and strong generalization: adaptation on the weak and holdout splits.

    Prints a table and writes evaluation.json in the run directory.
    """
    from ghp_pyro.saved_runs import load_run

    with user_errors(), _unfinished_on_interrupt("evaluate"):
        result = load_run(_latest_run(run_dir), device).evaluate(episodes, progress_bar(quiet))
    click.echo(f"{'split':<9}{'return':>10}{'first ep.':>11}{'oracle frac.':>14}")
    for split, s in result["splits"].items():
        frac = "-" if s["oracle_fraction"] is None else f"{s['oracle_fraction']:.3f}"
        click.echo(f"{split:<9}{s['return']:>10.2f}{s['first_episode_return']:>11.2f}"
                   f"{frac:>14}")


@main.command(name="config", short_help="Print the resolved configuration as YAML.")
@click.option("--env", "env_name", type=ENV, default=None,
              help=ENV_HELP + " Default: the --config file's env, else cartpole-swingup.")
@click.option("--preset", "preset_name", default=None, type=PRESET_CHOICE,
              help="Default: the --config file's preset, else cpu.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="A YAML file of overrides to apply.")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="Override one setting of the preset (and of --config), e.g. --set "
                   "loop.rounds=2 --set model.dynamics_hidden=[64,64]; repeatable, checked "
                   "as a YAML file's values are.")
def config_cmd(env_name, preset_name, config_file, sets):
    """Print the resolved configuration as YAML (a starting point for --config)."""
    from ghp_pyro.config import parse_sets, resolve

    with user_errors():
        click.echo(resolve(env_name, preset_name, config_file, parse_sets(sets)).to_yaml(),
                   nl=False)


@main.command(short_help="Draw learning, adaptation and posterior plots of runs.")
@click.argument("run_dirs", nargs=-1, required=True, type=click.Path(file_okay=False))
@click.option("--out", type=click.Path(), default=None,
              help="Where to write the PNGs (default: the first run).")
@click.option("--sites", default=None,
              help="Latent sites to draw in posteriors.png, comma separated (default: all, "
                   "global ones included).")
def plot(run_dirs, out, sites):
    """Learning curves, the models' diagnostics per round, adaptation curves and latent
    posteriors of runs, as PNG files.

    Curves are means with 95% bootstrap intervals over seeds and tasks, one line per structure.
    model_diagnostics.png: the oracle fraction per round beside the one-step errors of the
    model that planned each round on its episodes (no training had seen them yet) and its
    optimism (the return its plans promised over the horizon, minus what the env gave).
    With runs of several structures, also the paper's three claims tested on them (claims.md,
    claims.json, claims.png: paired differences per seed and task with 95% bootstrap
    intervals and a verdict each, and a second interval with whole seeds as the units, a
    t-interval). One run per structure and seed.
    With PEARL runs beside structured or joint ones, also sample_efficiency.json: the steps
    PEARL needs to reach the model's final training return, over the model's steps.
    """
    from ghp_pyro.plots import check_plot_inputs, plot_runs
    from ghp_pyro.saved_runs import load_posterior_run

    with user_errors():
        if out:
            check_dir(out, "--out")
        chosen = [x.strip() for x in sites.split(",") if x.strip()] if sites else None
        inputs = check_plot_inputs([Path(d) for d in run_dirs], Path(out) if out else None,
                                   notify=lambda message: click.echo(message, err=True))
        posterior_run = load_posterior_run([rd.path for rd in inputs.runs])
        written = plot_runs(inputs, posterior_run, sites=chosen)
    for path in written:
        click.echo(str(path))
        if path.name == "claims.json":
            for c in json.loads(path.read_text()).get("return", {}).get("comparisons", []):
                if c["n"]:
                    click.echo(f"  {c['claim']}: {c['metric']} {c['a']} - {c['b']} = "
                               f"{c['mean']:.2f} [{c['lo']:.2f}, {c['hi']:.2f}]: {c['verdict']}"
                               f"; over seeds [{c['seed_lo']:.2f}, {c['seed_hi']:.2f}]: "
                               f"{c['seed_verdict']}")
        if path.name == "sample_efficiency.json":
            for r in json.loads(path.read_text()):
                bound = "" if r["reached"] else " (lower bound: PEARL never reached it)"
                click.echo(f"  PEARL needs {r['ratio']}x the steps of {r['model']} to reach its "
                           f"final return {r['model_final_return']}{bound}")


main.add_command(bench)
main.add_command(pearl)
main.add_command(sweep)
main.add_command(toy)


if __name__ == "__main__":
    sys.exit(main())
