"""``ghp-pyro toy``: the paper's didactic example (Figure 2), see :mod:`ghp_pyro.toy`.

Import-light: torch and Pyro are imported inside the command, so attaching it to the main
CLI group costs nothing until it runs.
"""

from __future__ import annotations

from pathlib import Path

import click


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--out", "out_dir", default="runs/toy", show_default=True,
              type=click.Path(file_okay=False), help="Directory for toy.json and toy.png.")
@click.option("--episodes", default=5, show_default=True,
              help="Episodes per task (1: random; the goal moves in episode 4).")
@click.option("--seed", default=0, show_default=True, help="Seed of every random draw.")
@click.option("--steps", default=200, show_default=True, help="Steps per planned episode.")
@click.option("--random-steps", default=200, show_default=True,
              help="Steps of the random episode 1.")
@click.option("--population", default=100, show_default=True, help="CEM candidates.")
@click.option("--particles", default=4, show_default=True,
              help="Posterior samples (particles) per candidate.")
@click.option("--horizon", default=15, show_default=True, help="Planning horizon.")
@click.option("--svi-steps", default=400, show_default=True, help="SVI steps per episode.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def toy(
    out_dir: str,
    episodes: int,
    seed: int,
    steps: int,
    random_steps: int,
    population: int,
    particles: int,
    horizon: int,
    svi_steps: int,
    quiet: bool,
) -> None:
    """Infer the cartpole's hidden parameters (action scale, pole length, goal) from the
    known dynamics and reward, and control by CEM under the posterior; the goal moves in
    episode 4. Writes toy.json and toy.png under --out."""
    from ghp_pyro.toy import ToyConfig, ToyError, run_toy

    try:
        config = ToyConfig(
            episodes=episodes, seed=seed, steps=steps, random_steps=random_steps,
            population=population, particles=particles, horizon=horizon, svi_steps=svi_steps,
        )
    except ToyError as e:  # "svi_steps must be ..." -> "--svi-steps must be ...", the flag's name
        field, _, rest = str(e).splitlines()[0].partition(" ")
        raise click.UsageError(f"--{field.replace('_', '-')} {rest}") from None
    try:
        result = run_toy(config, progress=not quiet, out=Path(out_dir))
    except ToyError as e:  # a diverged SVI: not the user's input
        raise click.ClickException(str(e).splitlines()[0]) from None
    for task in result["tasks"]:
        rows = task["episodes"]
        first = rows[1]
        params = "  ".join(
            f"{k} {first[k]['mean']:.3f}±{first[k]['std']:.1e} (true {first[k]['true']:g})"
            for k in ("eta_a", "eta_l", "eta_x")
        )
        dists = " ".join(f"{r['distance']:.2f}" for r in rows[1:])
        click.echo(f"pole {task['pole_length']}: after episode 1: {params}")
        click.echo(f"  distance per episode (m): {dists}")
    click.echo(f"wrote {Path(out_dir) / 'toy.json'} and {Path(out_dir) / 'toy.png'}"
               f" in {result['wall_s']:.0f} s")
