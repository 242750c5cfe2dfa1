"""``ghp-pyro pearl``: train the PEARL baseline, see :mod:`ghp_pyro.baselines.pearl`.

The options' choices (families, presets, task sets) come from the library's own lists.
"""

from __future__ import annotations

from pathlib import Path

import click

from ghp_pyro.baselines.pearl import (
    KIND,
    PEARL_PRESETS,
    PearlConfig,
    default_run_dir,
    fit_pearl,
    pearl_preset,
)
from ghp_pyro.baselines.pearl import TASK_SETS as PEARL_TASK_SETS
from ghp_pyro.cli.common import (
    ENV,
    ENV_HELP,
    RUN_DIR,
    SEED,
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
from ghp_pyro.config import read_yaml
from ghp_pyro.envs.families import DEFAULT_ENV, FAMILIES, get_family
from ghp_pyro.run_dir import RunDir, first_difference

ENV_NAMES = tuple(FAMILIES)
PRESETS = PEARL_PRESETS
TASK_SETS = PEARL_TASK_SETS


def _iteration_postfix(line: dict) -> str:
    extra = f", q loss {line['q_loss']:.3g}" if "q_loss" in line else ""
    return f"return {line['return']:.2f}{extra}"


@click.command(short_help="Train PEARL, the model-free baseline, on a family's tasks.",
               context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--env", "env_name", type=ENV, default=None,
              help=f"{ENV_HELP} Default: {DEFAULT_ENV}.")
@click.option("--preset", "preset_name", type=click.Choice(PRESETS), default=None,
              help="smoke: seconds (tests); cpu: the cartpole family on a 2-core CPU in about "
                   "40 minutes; paper: the original's hyperparameters (GPU scale). "
                   "Default: cpu.")
@click.option("--tasks", "task_set", type=click.Choice(TASK_SETS), default=None,
              help="train: the family's training tasks (PEARL); wide: the larger 'wide' task "
                   "set, never the weak or holdout tasks (PEARL-N). Default: train.")
@click.option("--seed", type=SEED, default=None, help="Run seed (default 0).")
@click.option("--reward-scale", type=float, default=None,
              help="The reward's multiplier in SAC's Bellman target, which sets the entropy "
                   "trade-off (SAC in its first form has no learned temperature): larger is "
                   "greedier. Default: the preset's, 5 as in the original.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="YAML file setting any PEARL config value over the preset's, e.g. "
                   "'encoder_hidden: [200, 200, 200]' or 'iterations: 160' (its env, preset "
                   "and tasks pick the preset when the flags are not given; the flags win).")
@click.option("--run-dir", type=RUN_DIR, default=None,
              help="Run directory (default: runs/<env>_pearl_seed<seed>, or "
                   "runs/<env>_pearl-wide_seed<seed> with --tasks wide).")
@click.option("--resume", is_flag=True,
              help="Continue the run in --run-dir from its last completed iteration.")
@threads_option
@click.option("--quiet", is_flag=True, help="No progress bar.")
def pearl(env_name: str | None, preset_name: str | None, task_set: str | None,
          seed: int | None, reward_scale: float | None, config_file: str | None,
          run_dir: str | None, resume: bool, quiet: bool) -> None:
    """Train PEARL (Rakelly et al., ICML 2019), the model-free meta-RL baseline.

    SAC with twin Q nets, a value net and a tanh-Gaussian policy, conditioned on a task latent
    z inferred by a permutation-invariant context encoder (a product of Gaussian factors, one
    per transition). Each iteration collects episodes on sampled training tasks with z from
    the prior and from the posterior, then takes gradient steps on meta-batches of tasks.

    The run directory gets config.yaml, metrics.jsonl (one line per episode), a checkpoint
    after every iteration and summary.json. Test it on unseen tasks with
    `ghp-pyro evaluate --run-dir DIR`: one episode with z from the prior, then z from the
    posterior of everything collected in the task.
    """
    with user_errors():
        cfg, run_dir = _resolve(env_name, preset_name, task_set, seed, reward_scale,
                                config_file, run_dir, resume)
        check_cuda(cfg.device)

    banner = (f"pearl ({cfg.structure}) on {cfg.env} ({cfg.preset} preset, seed {cfg.seed}) "
              f"-> {run_dir}")
    try:
        with user_errors():
            bar = announced(progress_bar(quiet, "iteration", _iteration_postfix), banner)
            summary = fit_pearl(cfg, get_family(cfg.env), run_dir, resume=resume, progress=bar)
    except KeyboardInterrupt:
        exit_interrupted("pearl", run_dir, "iteration")
    train = summary["train"]
    click.echo(f"done in {summary['wall_s']:.0f} s, {summary['total_steps']} steps; "
               f"training tasks: return {train['return']}"
               f"{oracle_part(train['oracle_fraction'])}")


def _resolve(env_name: str | None, preset_name: str | None, task_set: str | None,
             seed: int | None, reward_scale: float | None, config_file: str | None,
             run_dir: str | None, resume: bool) -> tuple[PearlConfig, str]:
    """The config and run directory of the command (bad input raises one-line errors)."""
    if resume and config_file is not None:
        fail("--resume continues a run with its own config.yaml; drop --config")
    fresh = _fresh_config(env_name, preset_name, task_set, seed, reward_scale, config_file)
    run_dir = run_dir or str(default_run_dir(fresh))
    path = Path(run_dir)
    if not resume:
        check_dir(path, "--run-dir")
        # (metrics without a checkpoint: interrupted before its first iteration, started over)
        held = [n for n in ("checkpoint.pt", "summary.json", "evaluation.json")
                if (path / n).exists()]
        if held:
            fail(f"{run_dir} already holds a run ({', '.join(held)}); pass --resume to "
                 "continue it, or --run-dir for a new one")
        return fresh, run_dir
    if not (path / "config.yaml").exists():
        fail(f"--resume: {run_dir} holds no run to resume")
    if RunDir(path).kind != KIND:
        fail(f"--resume: {run_dir} holds a GHP-MDP run, not a PEARL run")
    cfg = PearlConfig.load(path / "config.yaml")
    held = {"env": cfg.env, "task set": cfg.tasks, "seed": cfg.seed, "preset": cfg.preset,
            "reward scale": cfg.reward_scale}
    given = {what: value for what, value in
             zip(held, (env_name, task_set, seed, preset_name, reward_scale))
             if value is not None}
    if diff := first_difference({what: held[what] for what in given}, given):
        what, saved, value = diff
        fail(f"{run_dir} holds a run of {what} {saved}, not {value}")
    return cfg, run_dir


def _fresh_config(env_name: str | None, preset_name: str | None, task_set: str | None,
                  seed: int | None, reward_scale: float | None, config_file: str | None
                  ) -> PearlConfig:
    """The preset, then the ``--config`` file's values, then the flags' (the last wins)."""
    values = read_yaml(config_file) if config_file is not None else {}
    picks = {"env": env_name, "preset": preset_name, "tasks": task_set}
    for key, flag in picks.items():  # the file's env, preset and task set, unless flagged
        picks[key] = flag if flag is not None else values.pop(key, None)
    for value, valid, what in ((picks["preset"], PRESETS, "preset"),
                               (picks["tasks"], TASK_SETS, "task set")):
        if value is not None and value not in valid:
            fail(f"unknown {what} {value!r} in {config_file}; valid: {', '.join(valid)}")
    preset = pearl_preset(get_family(picks["env"] or DEFAULT_ENV).key, picks["preset"] or "cpu",
                          picks["tasks"] or "train")
    flags = {k: v for k, v in (("seed", seed), ("reward_scale", reward_scale)) if v is not None}
    return PearlConfig.from_dict({**preset.to_dict(), **values, **flags})
