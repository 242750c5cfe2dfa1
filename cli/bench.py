"""``ghp-pyro bench``: benchmarks of the hot paths, each measured in one process
(:mod:`ghp_pyro.benchmarks.fit`, :mod:`~ghp_pyro.benchmarks.planner`,
:mod:`~ghp_pyro.benchmarks.mbrl`, :mod:`~ghp_pyro.benchmarks.svi`,
:mod:`~ghp_pyro.benchmarks.storage`; numbers in docs/BENCHMARKS.md)."""

from __future__ import annotations

import json

import click

from ghp_pyro.cli.common import (
    COUNT,
    DEVICE,
    ENV,
    ENV_HELP,
    PRESET_CHOICE,
    SEED,
    threads_option,
    user_errors,
)
from ghp_pyro.config import STRUCTURE_NAMES


@click.group(short_help="Benchmarks of the hot paths, measured in one process.",
             context_settings={"help_option_names": ["-h", "--help"]})
def bench() -> None:
    """Benchmarks, measured in one process (timings interleaved with their baselines)."""


@bench.command(short_help="Full CEM / TS-infinity planning steps against a baseline.")
@click.option("--obs-dim", type=COUNT, default=4, show_default=True, help="Observation size.")
@click.option("--act-dim", type=COUNT, default=1, show_default=True, help="Action size.")
@click.option("--latent-dim", type=click.IntRange(min=0),
              default=4, show_default=True, help="Latent size of each net.")
@click.option("--hidden", type=COUNT, default=200, show_default=True, help="Dynamics hidden width.")
@click.option("--layers", type=COUNT, default=4, show_default=True, help="Dynamics hidden layers.")
@click.option("--ensemble", type=COUNT, default=5, show_default=True, help="Ensemble members.")
@click.option("--population", type=COUNT, default=350, show_default=True, help="CEM candidates.")
@click.option("--particles", type=COUNT, default=20, show_default=True,
              help="Particles per candidate.")
@click.option("--horizon", type=COUNT, default=15, show_default=True, help="Planning horizon.")
@click.option("--iterations", type=COUNT, default=5, show_default=True, help="CEM iterations.")
@click.option("--repeats", type=COUNT, default=3, show_default=True,
              help="Timed rounds (after a warm-up).")
@click.option("--device", type=DEVICE, default="cpu", show_default=True,
              help="cpu, cuda or cuda:N.")
@threads_option
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def planner(
    obs_dim: int,
    act_dim: int,
    latent_dim: int,
    hidden: int,
    layers: int,
    ensemble: int,
    population: int,
    particles: int,
    horizon: int,
    iterations: int,
    repeats: int,
    device: str,
    as_json: bool,
) -> None:
    """Full CEM / TS-infinity planning steps on random nets, against the straightforward
    implementation and the roofline matmul. Defaults: mbrl-lib's PETS cartpole sizes."""
    if particles % ensemble:
        raise click.UsageError(f"--particles ({particles}) must be a multiple of --ensemble")
    from ghp_pyro.benchmarks.planner import bench_planner

    result = bench_planner(
        obs_dim=obs_dim,
        act_dim=act_dim,
        latent_dim=latent_dim,
        hidden=hidden,
        layers=layers,
        ensemble=ensemble,
        population=population,
        particles=particles,
        horizon=horizon,
        iterations=iterations,
        device=device,
        repeats=repeats,
        progress=lambda message: click.echo(message, err=True),
    )
    if as_json:
        click.echo(json.dumps(result))
        return
    click.echo(
        f"planner: obs {obs_dim}, act {act_dim}, latent {latent_dim}, {layers}x{hidden}, "
        f"{ensemble} members, population {population}, {particles} particles, "
        f"horizon {horizon}, {iterations} iterations on {result['device']} "
        f"(torch {result['torch']}, {result['threads']} threads)"
    )
    rows = [
        ("ours", result["seconds_per_step"], result["gflop_per_s"]),
        (
            "straightforward",
            result["straightforward_seconds_per_step"],
            result["straightforward_gflop_per_s"],
        ),
    ]
    click.echo(f"  {'':16} {'s/step':>9} {'GFLOP/s':>9}")
    for name, seconds, gflops in rows:
        click.echo(f"  {name:16} {seconds:9.3f} {gflops:9.1f}")
    click.echo(f"  {'roofline matmul':16} {'':9} {result['roofline_gflop_per_s']:9.1f}")
    click.echo(
        f"  model steps/s {result['model_steps_per_s']:,.0f}; speedup "
        f"{result['speedup']:.2f}x; roofline fraction {result['roofline_fraction']:.2f}"
    )


@bench.command(short_help="One SVI step against a hand-written torch step.")
@click.option("--env", type=ENV, default="crippled-leg-direction-ant", show_default=True,
              help=ENV_HELP + " Its structured model is timed.")
@click.option("--hidden", default="256,256,256", show_default=True,
              help="Dynamics hidden sizes, comma separated (the paper's 3x256).")
@click.option("--ensemble", type=COUNT, default=5, show_default=True, help="Ensemble members.")
@click.option("--batch-size", type=COUNT, default=256, show_default=True,
              help="Transitions per member.")
@click.option("--repeats", type=COUNT, default=30, show_default=True, help="Timed steps of each.")
@threads_option
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def svi(env: str, hidden: str, ensemble: int, batch_size: int, repeats: int,
        as_json: bool) -> None:
    """One SVI step (Trace_ELBO, 2 vectorized particles) of the structured model against a
    hand-written torch step of the same ELBO on the same data and nets, interleaved."""
    try:
        sizes = tuple(int(h) for h in hidden.split(","))
    except ValueError:
        sizes = ()
    if not sizes or min(sizes) < 1:
        raise click.UsageError(f"--hidden {hidden!r}: expected sizes >= 1 like 256,256,256")
    from ghp_pyro.benchmarks.svi import bench_svi

    result = bench_svi(env=env, hidden=sizes, ensemble=ensemble, batch_size=batch_size,
                       repeats=repeats)
    if as_json:
        click.echo(json.dumps(result))
        return
    click.echo(f"structured model on {env}, {ensemble} x {hidden}, batch {batch_size}/member")
    click.echo(f"pyro SVI step   {result['pyro_ms']:8.2f} ms")
    click.echo(f"hand-written    {result['torch_ms']:8.2f} ms")
    click.echo(f"ratio           {result['ratio']:8.3f}  (of the medians)")
    click.echo(f"pair ratio      {result['pair_ratio']:8.3f}  (median of back-to-back pairs)")


@bench.command(short_help="Bytes and seconds of saving a fit's replay buffer.")
@click.option("--episodes", type=COUNT, default=372, show_default=True,
              help="Episodes of the synthetic run (default: the paper's Ant budget).")
@click.option("--steps", type=COUNT, default=1000, show_default=True,
              help="Transitions per episode.")
@click.option("--obs-dim", type=COUNT, default=27, show_default=True, help="Observation size.")
@click.option("--act-dim", type=COUNT, default=8, show_default=True, help="Action size.")
@click.option("--dir", "directory", type=click.Path(file_okay=False, exists=True), default=None,
              help="Where the temporary files go (default: the system's temp directory).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def storage(episodes: int, steps: int, obs_dim: int, act_dim: int, directory: str | None,
            as_json: bool) -> None:
    """Bytes written and seconds spent saving a fit's replay buffer over a whole run: one file
    per episode (what a fit does) against the whole buffer in every checkpoint (before)."""
    from ghp_pyro.benchmarks.storage import bench_storage

    with user_errors():  # a read-only or full --dir: one line
        result = bench_storage(episodes, steps, obs_dim, act_dim, directory=directory)
    if as_json:
        click.echo(json.dumps(result))
        return
    click.echo(f"{result['transitions']} transitions in {episodes} episodes of {steps}")
    for name, label in (("episode_files", "episode files"), ("whole_buffer", "whole buffer")):
        r = result[name]
        click.echo(f"{label:<14}{r['bytes'] / 1e9:9.3f} GB {r['save_s']:9.2f} s "
                   f"({r['bytes_per_transition']:.0f} bytes per transition)")
    a = result["append_s"]
    click.echo(f"appending in memory: {a['doubling']:.2f} s (doubling) vs "
               f"{a['concatenate']:.2f} s (concatenating)")


@bench.command("fit", short_help="One round of a fit, by its parts.")
@click.option("--env", type=ENV, default="cartpole-swingup", show_default=True,
              help=ENV_HELP + " The round's.")
@click.option("--structure", type=click.Choice(STRUCTURE_NAMES), default="structured",
              show_default=True, help="The structure whose round is timed.")
@click.option("--preset", "preset_name", type=PRESET_CHOICE, default="cpu", show_default=True,
              help="Sizes of the round.")
@click.option("--seed", type=SEED, default=0, show_default=True,
              help="Run seed.")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="Override one setting of the preset, as fit's --set does, e.g. --set "
                   "train.steps=500; repeatable.")
@threads_option
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def fit_round(env: str, structure: str, preset_name: str, seed: int, sets: tuple[str, ...],
              as_json: bool) -> None:
    """One round of a fit: training, then one planned episode of every training task in
    lockstep, with the time of each part, tasks per second and the planner's GFLOP/s."""
    from ghp_pyro.benchmarks.fit import bench_fit
    from ghp_pyro.config import parse_sets, resolve

    with user_errors():  # a bad --set: one line, before any work
        settings = parse_sets(sets)
        resolve(env, preset_name, None, settings, structure=structure, seed=seed)
    click.echo(f"one {preset_name}-preset round of {structure} on {env} ...", err=True)
    r = bench_fit(env, structure, preset_name, seed, settings)
    if as_json:
        click.echo(json.dumps(r))
        return
    click.echo(f"{structure} on {env}, {preset_name} preset, {r['tasks']} tasks "
               f"({r['cpu']}, {r['threads']} threads)")
    click.echo(f"  training     {r['train_s']:8.2f} s  ({r['train_ms_per_step']:.1f} ms per "
               f"SVI step, {r['train_steps']} steps)")
    click.echo(f"  planning     {r['plan_s']:8.2f} s  ({r['plan_ms_per_step']:.1f} ms per "
               f"lockstep step of all tasks, {r['planning_steps']} steps)")
    click.echo(f"  env steps    {r['env_s']:8.2f} s  ({r['env_steps']} steps)")
    click.echo(f"  other        {r['other_s']:8.2f} s")
    click.echo(f"  round        {r['round_s']:8.2f} s  ({r['tasks_per_s']:.3f} tasks/s)")
    click.echo(f"  planner {r['planner_gflop_per_s']:.1f} GFLOP/s; roofline matmul "
               f"{r['roofline_gflop_per_s']:.1f} GFLOP/s at {r['roofline_shape']}; fraction "
               f"{r['roofline_fraction']:.2f}")


@bench.command("mbrl", short_help="Our planner against mbrl-lib's PETS planner.")
@click.option("--repeats", type=COUNT, default=3, show_default=True,
              help="Timed rounds (one step of each), after a warm-up.")
@click.option("--propagation", type=click.Choice(["fixed_model", "random_model"]),
              default="fixed_model", show_default=True,
              help="mbrl-lib's particle propagation: fixed_model is TS-infinity (as ours); "
                   "random_model (TS-1) is their PETS config's value.")
@click.option("--mbrl-ensemble-size", type=COUNT, default=None,
              help="Members of mbrl-lib's ensemble (default: their 7, of which 5 elites plan).")
@threads_option
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def mbrl(repeats: int, propagation: str, mbrl_ensemble_size: int | None, as_json: bool) -> None:
    """Our planner against mbrl-lib 0.2.0's own PETS planner (CEM, TS-infinity) at its
    cartpole sizes, in one process; needs mbrl-lib installed beside ghp-pyro."""
    from ghp_pyro.benchmarks.mbrl import bench_mbrl, check_mbrl_ensemble_size

    try:  # the size alone: a ValueError from the run itself is a bug, not a usage error
        check_mbrl_ensemble_size(mbrl_ensemble_size)
    except ValueError as e:
        raise click.UsageError(str(e)) from None
    try:
        r = bench_mbrl(repeats, propagation=propagation, mbrl_ensemble_size=mbrl_ensemble_size)
    except ImportError as e:
        raise click.UsageError(str(e).splitlines()[0]) from None
    if as_json:
        click.echo(json.dumps(r))
        return
    click.echo(f"PETS cartpole sizes: {r['hidden']} x {r['members_planning']} members, "
               f"population {r['population']}, {r['particles']} particles, horizon "
               f"{r['horizon']}, {r['iterations']} iterations ({r['cpu']}, {r['threads']} "
               f"threads)")
    click.echo(f"  ours      {r['ours_seconds_per_step']:8.3f} s/step")
    click.echo(f"  mbrl-lib  {r['mbrl_seconds_per_step']:8.3f} s/step")
    click.echo(f"  speedup   {r['speedup']:8.2f}x")
