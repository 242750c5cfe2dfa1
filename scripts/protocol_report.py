"""The protocol's report (docs/PROTOCOL.md), rebuilt from the committed per-run files.

    python scripts/protocol_report.py [--runs DIR] [--true-reward-runs DIR] [--pearl-runs DIR]
                                      [--out DIR]

With no options (the committed report), reads the finished runs (a ``summary.json`` and both
evaluations) under ``docs/results/protocol/runs`` and, where there are any, the true-reward
runs under ``docs/results/protocol/true_reward_runs``. Writes into ``docs/results/protocol/``:

- ``verdicts.md`` and ``verdicts.json``: the 8 comparisons decided by the protocol's rule
  (per-seed paired differences, their t-interval, the paired t-test, Holm's correction), the
  interval over (seed, task) pairs beside it, and each structure's metrics with the seeds'
  t-interval, the Specialist's test episodes reported as learning from scratch; then seed by
  seed, each comparison's paired difference and each structure's last training round;
- ``learning_curves.png``: the training tasks' oracle fraction per round against the
  environment steps (log axis), and the test episodes of both splits, mean over seeds with
  the seeds' 95% t-interval;
- ``true_reward.md`` and ``true_reward.png``: the reward-learning decomposition;
- ``pearl.md``, ``pearl.json`` and ``pearl.png``: the PEARL and PEARL-N seeds
  (``docs/results/protocol/pearl_runs``, config ``pearl.yaml``) beside the protocol's
  structures, and the sample-efficiency ratio.

Each option replaces one of those folders (``--out``: where the files are written); a missing
``--true-reward-runs`` or ``--pearl-runs`` folder holds no runs. Until every seed of the
protocol has finished, the tables say how many have. Exits with a message where no seed has
finished all four structures, or where the runs are not the protocol's
(:func:`protocol_problems`). ``cli(argv)`` is the same command, for a caller in Python;
:func:`main` takes the folders themselves.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from ghp_pyro import claims, palette
from ghp_pyro.config import Config, resolve
from ghp_pyro.run_dir import RunDir, structure_of

#: the protocol's study folder: its config, its committed runs and its report's files
STUDY = Path(__file__).resolve().parents[1] / "docs" / "results" / "protocol"
SEEDS = 10  # the protocol's seeds per structure: 0 to 9
CONFIG = STUDY / "protocol.yaml"
STRUCTURES = ("joint", "structured", "generalist", "specialist")
PEARL_KINDS = ("pearl", "pearl-wide")
#: PEARL's episodes that show what it has learned: z from the posterior (prior-z ones explore).
PEARL_LEARNED = ("posterior", "posterior_rl")
#: PEARL's level: the mean of its last 50 posterior-z episodes (10 iterations at the cpu preset).
LAST_EPISODES = 50
SPLITS = {"eval_weak": "weak (unseen combinations)", "eval_holdout": "holdout (goal x = 0.5)"}


def finished(root: Path) -> list[Path]:
    """The run directories under ``root`` with a summary and both evaluations."""
    out = []
    for d in sorted(p for p in root.glob("*_seed*") if p.is_dir()):
        rd = RunDir(d)
        if rd.summary.exists() and set(SPLITS) <= set(rd.adaptations()):
            out.append(d)
    return out


def complete_seeds(runs: list[Path], structures=STRUCTURES) -> list[Path]:
    """The runs of the seeds whose every structure has finished (a seed's runs are compared
    with each other, so a seed counts only when whole)."""
    by_seed = defaultdict(dict)
    for d in runs:
        by_seed[claims.seed_of(RunDir(d))][structure_of(RunDir(d))] = d
    return [d for seed in sorted(by_seed) if set(structures) <= set(by_seed[seed])
            for d in by_seed[seed].values()]


def protocol_problems(runs: list[Path], config: Path = CONFIG) -> list[str]:
    """What makes runs not the protocol's: a config other than ``config`` with the run's
    structure and seed, or a seed whose runs were made on different CPUs or code."""
    problems, machines = [], defaultdict(set)
    for d in runs:
        cfg = Config.load(d / "config.yaml")
        planned = resolve(None, None, config, structure=cfg.structure, seed=cfg.seed)
        mine, theirs = cfg.to_dict(), planned.to_dict()
        differ = sorted(k for k in set(mine) | set(theirs)
                        if k != "threads" and mine.get(k) != theirs.get(k))
        if differ:
            problems.append(f"{d.name}: {', '.join(differ)} differ from {config.name}")
        summary = json.loads(RunDir(d).summary.read_text())
        machines[cfg.seed].add((summary.get("cpu", "?"), summary.get("commit", "?")))
    problems += [f"seed {seed}: its runs were made on {sorted(m)} (one CPU and commit per seed)"
                 for seed, m in sorted(machines.items()) if len(m) > 1]
    return problems


def per_seed_rounds(rd: RunDir) -> tuple[list[float], list[int]]:
    """The mean oracle fraction over the training tasks per round, and the total steps at
    each round's end."""
    planned = [m for m in rd.read_scored_metrics() if m["phase"] == "train"]
    tasks = len({m["task"] for m in planned})
    rounds = [planned[i:i + tasks] for i in range(0, len(planned) - len(planned) % tasks, tasks)]
    known = [[m["oracle_fraction"] for m in r if m["oracle_fraction"] is not None] for r in rounds]
    return ([float(np.mean(k)) if k else np.nan for k in known],
            [max(m["total_steps"] for m in r) for r in rounds])


def per_seed_test(rd: RunDir, split: str) -> list[float]:
    """The mean oracle fraction over a split's tasks per test episode."""
    lines = rd.read_scored_metrics(rd.adaptations()[split] / "metrics.jsonl")
    by_episode = defaultdict(list)
    for m in lines:  # a missing fraction is left out, as claims reads them
        fraction = m["oracle_fraction"]
        by_episode[m["episode"]] += [] if fraction is None else [fraction]
    return [float(np.mean(v)) if v else np.nan for _, v in sorted(by_episode.items())]


def round_curves(rds: list[RunDir]) -> tuple[np.ndarray, np.ndarray]:
    """The seeds' per-round training curves over the rounds all of them have: the mean steps
    at each round's end, and a (seeds, rounds) array of oracle fractions."""
    curves = [per_seed_rounds(rd) for rd in rds]
    n = min(len(c[0]) for c in curves)
    return (np.mean([c[1][:n] for c in curves], axis=0),
            np.array([c[0][:n] for c in curves]))


def interval_cells(values: list[float]) -> tuple[float, float, float]:
    return claims.t_interval(values) if values else (np.nan, np.nan, np.nan)


def pair_interval(values: dict, a: str, b: str) -> tuple[float, float]:
    """The bootstrap interval over (seed, task) pairs of ``a - b`` (shown, deciding nothing),
    from one metric's values per structure (:func:`ghp_pyro.claims.collect`)."""
    va, vb = values.get(a, {}), values.get(b, {})
    diff = [va[k] - vb[k] for k in sorted(set(va) & set(vb))]
    if not diff:
        return np.nan, np.nan
    _, lo, hi = claims.bootstrap_interval(diff)
    return lo, hi


def metric_table(runs: list[Path]) -> list[dict]:
    """Each structure's metrics: mean over seeds of the per-seed means, t-interval."""
    values = claims.collect(runs, "oracle_fraction")
    rows = []
    for structure in STRUCTURES:
        row = {"structure": structure}
        for metric in claims.METRICS:
            per_pair = values[metric].get(structure, {})
            seeds = sorted({s for s, _ in per_pair})
            per_seed = [float(np.mean([v for (s, _), v in per_pair.items() if s == k]))
                        for k in seeds]
            row[metric] = interval_cells(per_seed)
        rows.append(row)
    return rows


def decided(seeds: list[int]) -> bool:
    """The verdicts are the protocol's once its seeds, 0 to 9, are all in; before, they
    decide nothing."""
    return seeds == list(range(SEEDS))


def machines(cpu_of_seed: dict[int, str]) -> str:
    """Which seeds ran on which CPU, e.g. ``AMD EPYC (seeds 0-5), Intel Xeon (seed 6)``: a
    seed's fits are compared only with each other, but seeds on other CPUs differ more."""
    seeds_of = defaultdict(list)
    for seed in sorted(cpu_of_seed):
        seeds_of[cpu_of_seed[seed]].append(seed)
    if len(seeds_of) == 1:
        return next(iter(seeds_of))

    def spans(seeds: list[int]) -> str:
        runs = [[seeds[0], seeds[0]]]
        for s in seeds[1:]:
            if s == runs[-1][1] + 1:
                runs[-1][1] = s
            else:
                runs.append([s, s])
        text = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs)
        return f"seed{'s' if len(seeds) > 1 else ''} {text}"

    return ", ".join(f"{cpu} ({spans(s)})" for cpu, s in seeds_of.items())


def verdict_markdown(tests: list[dict], pairs: list[tuple[float, float]], metrics: list[dict],
                     last_rounds: dict[str, dict[int, float]], seeds: list[int], commits: set,
                     cpu_of_seed: dict[int, str]) -> str:
    status = ("all of the protocol's seeds" if decided(seeds) else
              f"**provisional: {len(seeds)} of the protocol's {SEEDS} seeds** (the verdicts are "
              f"decided only when all {SEEDS} are in)")
    out = [f"Seeds {', '.join(map(str, seeds))}: {status}. CPU: {machines(cpu_of_seed)}; "
           f"commit: {', '.join(sorted(commits))}. Oracle fraction; effect = mean over seeds "
           "of the per-seed paired difference a - b; interval: 95% t over seeds; p: paired "
           "t-test over seeds, Holm-adjusted over the 8 comparisons.", "",
           "| claim | comparison (metric) | effect | 95% interval (seeds) | Holm p | "
           f"{'verdict' if decided(seeds) else 'verdict so far'} | (seed, task) pairs 95% |",
           "|---|---|---:|---|---:|---|---|"]
    for t, (plo, phi) in zip(tests, pairs):
        seed_cells = (f"[{t['lo']:+.3f}, {t['hi']:+.3f}] | {t['p_holm']:.3f}" if t["seeds"] >= 2
                      else "(one seed) | ")
        out.append(f"| {t['claim']} | {t['a']} - {t['b']} ({t['metric']}) | {t['effect']:+.3f} "
                   f"| {seed_cells} | **{t['verdict']}** | [{plo:+.3f}, {phi:+.3f}] |")
    out += ["", "Each structure's metrics (mean over seeds, 95% t-interval over seeds). The "
            "Specialist's test episodes are learning from scratch (a fresh model per test "
            "task), not generalization, and enter no comparison.", "",
            "| structure | " + " | ".join(claims.METRICS) + " |",
            "|---|" + "---|" * len(claims.METRICS)]
    for row in metrics:
        cells = [f"{m:.3f} [{lo:.3f}, {hi:.3f}]" if len(seeds) >= 2 else f"{m:.3f}"
                 for m, lo, hi in (row[k] for k in claims.METRICS)]
        out.append(f"| {row['structure']} | " + " | ".join(cells) + " |")
    seed_columns, seed_rule = " | ".join(map(str, seeds)) + " |", "---:|" * len(seeds)
    out += ["", "Seed by seed: each comparison's paired difference (the units the verdicts "
            "rest on).", "", "| comparison (metric) | " + seed_columns, "|---|" + seed_rule]
    for t in tests:  # per_seed is in the order of seeds: every seed here has all 4 structures
        out.append(f"| {t['a']} - {t['b']} ({t['metric']}) | "
                   + " | ".join(f"{v:+.3f}" for v in t["per_seed"]) + " |")
    out += ["", "Seed by seed: the training tasks' oracle fraction in the last round.", "",
            "| structure | " + seed_columns, "|---|" + seed_rule]
    for structure, by_seed in last_rounds.items():
        out.append(f"| {structure} | " + " | ".join(f"{by_seed[k]:.3f}" for k in seeds) + " |")
    return "\n".join(out) + "\n"


def _spread(ax, x, y: np.ndarray, colour, style: str, label: str | None,
            marker: str = "") -> None:
    """The mean over seeds (rows of ``y``) with the 95% t-interval over seeds as a band, or
    with each seed as a thin line while there are fewer than 3 (a t-interval on 1 degree of
    freedom spans the axis many times)."""
    stats = np.array([interval_cells(list(y[:, c])) for c in range(y.shape[1])])
    ax.plot(x, stats[:, 0], style + marker, color=colour, ms=3, label=label or "_")
    if len(y) < 3:
        for row in y:
            ax.plot(x, row, style, color=colour, lw=0.7, alpha=0.45)
    else:
        ax.fill_between(x, stats[:, 1], stats[:, 2], color=colour, alpha=0.15)


def plot_curves(by_structure: dict[str, list[RunDir]], path: Path, title: str,
                dashed: dict[str, list[RunDir]] | None = None) -> Path:
    """Training oracle fraction per round against steps (log), then each split's episodes."""
    fig, axes = palette.figure(1, 3, figsize=(16, 4.4), gridspec_kw={"width_ratios": [2, 1, 1]})
    axes = axes[0]
    for style, groups in (("-", by_structure), ("--", dashed or {})):
        for structure in palette.method_order(groups):
            rds = groups[structure]
            colour = palette.method_colour(structure)
            label = palette.label(structure) + (", true reward" if style == "--" else "")
            label += f" ({len(rds)})"
            x, y = round_curves(rds)
            _spread(axes[0], x, y, colour, style, label)
            if style == "--":
                continue
            # the Specialist meets a test task with an untrained model: in no comparison
            for ax, split in zip(axes[1:], SPLITS):
                y = np.array([per_seed_test(rd, split) for rd in rds])
                _spread(ax, np.arange(1, y.shape[1] + 1), y, colour, style, None, "o")
    palette.steps_axis(axes[0])
    axes[0].set_xlabel("environment steps (all training tasks)")
    axes[0].set_ylabel("oracle fraction, training tasks")
    for ax, split in zip(axes[1:], SPLITS):
        ax.set_xlabel("test episode")
        ax.set_ylabel("oracle fraction")
        ax.set_title(f"{SPLITS[split]}\n(the Specialist learns from scratch)", fontsize=9)
    axes[0].set_title("training tasks", fontsize=9)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.set_ylim(-0.1, 1.05)  # the oracle fraction's range; wide bands are cut at it
    palette.legend(fig, title="structure (seeds)")
    fig.suptitle(f"{title}\n({palette.SEEDS_CI}, or each seed thin while there are fewer "
                 "than 3)", fontsize=10)
    return palette.save(fig, path, dpi=110)


def grouped_any(runs: list[Path], kinds: tuple[str, ...]) -> dict[str, list[RunDir]]:
    out = defaultdict(list)
    for d in runs:
        out[structure_of(RunDir(d))].append(RunDir(d))
    return {s: out[s] for s in kinds if s in out}


def grouped(runs: list[Path]) -> dict[str, list[RunDir]]:
    return grouped_any(runs, STRUCTURES)


def mean_and_last_round(rd: RunDir) -> tuple[float, float]:
    """The training tasks' oracle fraction: mean over the rounds, and the last round's."""
    y = per_seed_rounds(rd)[0]
    return float(np.mean(y)), float(y[-1])


def true_reward_report(protocol: list[Path], true_runs: list[Path]) -> str:
    """Per (structure, seed): the training tasks' mean oracle fraction over the rounds with
    the learned reward (the protocol's run) and with the true reward, and the share of the
    learned-reward run's gap to the oracle that the true reward closes."""
    learned = {(structure_of(RunDir(d)), claims.seed_of(RunDir(d))): RunDir(d) for d in protocol}
    rows, shares = [], defaultdict(list)
    for d in true_runs:
        rd = RunDir(d)
        key = (structure_of(rd), claims.seed_of(rd))
        tr, tr_last = mean_and_last_round(rd)
        if key not in learned:  # its protocol seed has not run yet
            rows.append(f"| {key[0]} | {key[1]} | not run yet | {tr:.3f} | | - / {tr_last:.3f} |")
            continue
        lr, lr_last = mean_and_last_round(learned[key])
        share = (tr - lr) / (1.0 - lr)
        shares[key[0]].append(share)
        rows.append(f"| {key[0]} | {key[1]} | {lr:.3f} | {tr:.3f} | {share:.2f} | "
                    f"{lr_last:.3f} / {tr_last:.3f} |")
    out = ["Training tasks, mean oracle fraction over all rounds (`train_mean`), the protocol's "
           "run (learned reward) against the same seed with the planner on the true reward; "
           "share = (true - learned) / (1 - learned), the part of the gap to the oracle that "
           "knowing the reward closes. Last column: the last round alone.", "",
           "| structure | seed | learned reward | true reward | share of the gap | "
           "last round: learned / true |",
           "|---|---:|---:|---:|---:|---:|", *rows, ""]
    for structure, values in shares.items():
        m, lo, hi = interval_cells(values)
        spread = (f"[{lo:.2f}, {hi:.2f}] (95% t over {len(values)} seeds)" if len(values) > 1
                  else "(1 seed: no interval)")
        out.append(f"- {structure}: share {m:.2f} {spread}")
    return "\n".join(out) + "\n"


def scored_pearl_episodes(rd: RunDir) -> list[dict]:
    """A PEARL run's posterior-``z`` training episodes that have an oracle fraction."""
    return [m for m in rd.read_scored_metrics()
            if m["phase"] in PEARL_LEARNED and m["oracle_fraction"] is not None]


def pearl_curve(rd: RunDir, window: int) -> tuple[np.ndarray, np.ndarray]:
    """PEARL's training curve: at each posterior-``z`` episode, the total steps so far and the
    mean oracle fraction of the last ``window`` such episodes (as many as a latent model's
    round has, one per training task; all of them in a run that has fewer). Episodes on a task
    whose oracle scores nothing (no fraction: one of the ``wide`` tasks at the ``cpu``
    preset's planner) are left out."""
    lines = scored_pearl_episodes(rd)
    fraction = np.array([m["oracle_fraction"] for m in lines])
    steps = np.array([m["total_steps"] for m in lines])
    window = max(1, min(window, len(lines)))
    rolling = np.convolve(fraction, np.ones(window) / window, mode="valid")
    return steps[window - 1:], rolling


def first_reach(steps, curve, level: float) -> int | None:
    """The steps at the first point of ``curve`` at or above ``level`` (``None``: never)."""
    hit = np.flatnonzero(np.asarray(curve) >= level)
    return int(np.asarray(steps)[hit[0]]) if len(hit) else None


def sample_efficiency(protocol: list[Path], pearl_runs: list[Path]) -> dict:
    """PEARL's data against the structured model's, both ways round.

    - To the structured model's level: the steps PEARL needs until its curve reaches the
      structured model's last-round training oracle fraction (mean over the protocol's
      seeds), over the structured model's steps (mean over seeds); a seed that never reaches
      it gives a lower bound, its budget.
    - To PEARL's own level (the paper's framing: the latent models reach PEARL's performance
      with less data): PEARL's level is the mean of its last ``LAST_EPISODES`` posterior-z
      episodes; the ratio is the steps PEARL's curve first reaches it over the steps the
      structured model's rounds first reach it (mean over seeds). A noisy curve first
      crosses its own mean early, so this ratio leans in PEARL's favour.
    """
    structured = [RunDir(d) for d in protocol if structure_of(RunDir(d)) == "structured"]
    rounds = [per_seed_rounds(rd) for rd in structured]
    target = float(np.mean([fractions[-1] for fractions, _ in rounds]))
    model_steps = float(np.mean([steps[-1] for _, steps in rounds]))
    window = len({m["task"] for m in structured[0].read_metrics() if m["phase"] == "train"})
    out = {"target_oracle_fraction": target, "model_steps": model_steps, "window": window,
           "last_episodes": LAST_EPISODES,
           "model_seeds": sorted(claims.seed_of(rd) for rd in structured), "runs": {}}
    for kind in PEARL_KINDS:
        rows = []
        for d in pearl_runs:
            rd = RunDir(d)
            if structure_of(rd) != kind:
                continue
            steps, curve = pearl_curve(rd, window)
            total = int(rd.read_metrics()[-1]["total_steps"])
            at = first_reach(steps, curve, target)
            level = float(np.mean(pearl_curve(rd, 1)[1][-LAST_EPISODES:]))
            model_at = [first_reach(s, f, level) for f, s in rounds]
            model_at = [a if a is not None else s[-1] for a, (_, s) in zip(model_at, rounds)]
            level_at = first_reach(steps, curve, level - 1e-9)  # it does: level is a mean
            rows.append({"seed": claims.seed_of(rd), "reached": at is not None,
                         "steps": at if at is not None else total,
                         "ratio": (at if at is not None else total) / model_steps,
                         "level": level, "best": float(curve.max()), "total_steps": total,
                         "level_steps": level_at, "model_level_steps": float(np.mean(model_at)),
                         "level_ratio": level_at / float(np.mean(model_at))})
        if rows:
            out["runs"][kind] = sorted(rows, key=lambda r: r["seed"])
    return out


def geometric_interval(ratios: list[float]) -> tuple[float, float, float]:
    """The geometric mean of ratios and the 95% t-interval over seeds of their logs."""
    return tuple(float(np.exp(v)) for v in interval_cells(list(np.log(ratios))))


def pearl_report(protocol: list[Path], pearl_runs: list[Path], out: Path) -> str:
    """``pearl.md``/``.json``/``.png``: PEARL's seeds, the ratio, the curves beside the models'
    (a run whose oracle did none of its tasks has no curve: it is named and left out)."""
    unscored = [d for d in pearl_runs if not scored_pearl_episodes(RunDir(d))]
    pearl_runs = [d for d in pearl_runs if d not in unscored]
    note = [f"Left out, no oracle fraction (its oracle did none of its tasks): {d.name}"
            for d in unscored]
    if not pearl_runs:
        (out / "pearl.json").write_text(json.dumps({"runs": {}, "unscored": [
            d.name for d in unscored]}, indent=1) + "\n")
        md = "\n".join(note) + "\n"
        (out / "pearl.md").write_text(md)
        return md
    eff = sample_efficiency(protocol, pearl_runs)
    eff["unscored"] = [d.name for d in unscored]
    (out / "pearl.json").write_text(json.dumps(eff, indent=1) + "\n")
    lines = [f"Target: the structured model's last training round, oracle fraction "
             f"{eff['target_oracle_fraction']:.3f} (mean over protocol seeds "
             f"{', '.join(map(str, eff['model_seeds']))}), reached by it in "
             f"{eff['model_steps']:,.0f} steps. PEARL's curve: the mean oracle fraction of its "
             f"last {eff['window']} posterior-z training episodes. Ratio = PEARL's steps to "
             "reach the target / the structured model's; a seed that never reaches it gives "
             "its budget over the model's steps, a lower bound (\u2265). PEARL's level: the "
             f"mean of its last {eff['last_episodes']} posterior-z episodes; level ratio = the "
             "steps PEARL's curve first reaches its level over the steps the structured "
             "model's rounds first do (mean over its seeds).", "",
             "| method | seed | steps | level | best | reached target at | ratio | "
             "level reached at: PEARL / structured | level ratio |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for kind, rows in eff["runs"].items():
        for r in rows:
            reach = f"{r['steps']:,}" if r["reached"] else "never"
            ratio = f"{r['ratio']:.1f}" if r["reached"] else f"\u2265 {r['ratio']:.1f}"
            lines.append(f"| {kind} | {r['seed']} | {r['total_steps']:,} | {r['level']:.3f} | "
                         f"{r['best']:.3f} | {reach} | {ratio} | {r['level_steps']:,} / "
                         f"{r['model_level_steps']:,.0f} | {r['level_ratio']:.1f} |")
    lines.append("")
    for kind, rows in eff["runs"].items():
        level = interval_cells([r["level"] for r in rows])
        ratios = [r["ratio"] for r in rows]
        if all(r["reached"] for r in rows):
            m, lo, hi = geometric_interval(ratios)
            ratio = (f"ratio {m:.1f}x (geometric mean, 95% t-interval over seeds of the log "
                     f"ratio: [{lo:.1f}, {hi:.1f}])")
        else:
            missed = sum(not r["reached"] for r in rows)
            ratio = (f"ratio at least {min(ratios):.1f}x for every seed ({missed} of "
                     f"{len(rows)} never reached the target: their ratio is only bounded "
                     "below by the budget)")
        m, lo, hi = geometric_interval([r["level_ratio"] for r in rows])
        lines.append(f"- {kind} ({len(rows)} seeds): level {level[0]:.3f} [{level[1]:.3f}, "
                     f"{level[2]:.3f}] of the oracle (95% t over seeds); {ratio}; level ratio "
                     f"{m:.1f}x [{lo:.1f}, {hi:.1f}] (geometric mean, 95% t over seeds of the "
                     "log).")
    lines += ["", "Test episodes (oracle fraction, mean over the split's tasks, then over seeds; "
              "PEARL's episode 1 acts with z from the prior, the rest with the posterior of "
              "the task's episodes so far):", "",
              "| method | seeds | " + " | ".join(f"{SPLITS[s].split(' ')[0]} ep. 1 / mean 2-5"
                                               for s in SPLITS) + " |",
              "|---|---:|" + "---|" * len(SPLITS)]
    pearl_groups = grouped_any(pearl_runs, PEARL_KINDS)
    for kind, rds in {**grouped(protocol), **pearl_groups}.items():
        cells = []
        for split in SPLITS:
            y = np.array([per_seed_test(rd, split) for rd in rds])
            cells.append(f"{y[:, 0].mean():.3f} / {y[:, 1:].mean():.3f}")
        lines.append(f"| {kind} | {len(rds)} | " + " | ".join(cells) + " |")
    plot_pearl(grouped(protocol), pearl_groups, eff, out / "pearl.png")
    md = "\n".join(lines + (["", *note] if note else [])) + "\n"
    (out / "pearl.md").write_text(md)
    return md


def plot_pearl(models: dict[str, list[RunDir]], pearls: dict[str, list[RunDir]], eff: dict,
               path: Path) -> Path:
    """Training oracle fraction against steps (log): the protocol's structures per round,
    PEARL's rolling curve (over its level's episodes) per seed (thin) and its mean over seeds
    (thick)."""
    fig, axes = palette.figure(1, 1, figsize=(9.5, 4.8))
    ax = axes[0, 0]
    for structure in palette.method_order(models):
        rds = models[structure]
        x, y = round_curves(rds)
        ax.plot(x, y.mean(axis=0), "-o", ms=3, color=palette.method_colour(structure),
                label=f"{palette.label(structure)} ({len(rds)})")
    for kind, rds in pearls.items():
        curves = [pearl_curve(rd, LAST_EPISODES) for rd in rds]  # smoother to the eye
        colour = palette.method_colour(kind)
        for x, y in curves:
            ax.plot(x, y, color=colour, lw=0.6, alpha=0.5)
        n = min(len(y) for _, y in curves)
        ax.plot(np.mean([x[:n] for x, _ in curves], axis=0),
                np.mean([y[:n] for _, y in curves], axis=0), color=colour, lw=2,
                label=f"{palette.label(kind)} ({len(rds)})")
    ax.axhline(eff["target_oracle_fraction"], color=palette.REFERENCE, ls=":", lw=1,
               label="structured, last round (the target)")
    palette.steps_axis(ax)
    ax.set_xlabel("environment steps (all training tasks)")
    ax.set_ylabel("oracle fraction, training tasks")
    ax.grid(alpha=0.3)
    palette.legend(fig, title="method (seeds)")
    seeds = {claims.seed_of(rd) for rds in {**models, **pearls}.values() for rd in rds}
    fig.suptitle(f"PEARL and PEARL-N beside the protocol's structures: "
                 f"{palette.describe('cartpole-swingup', ['cpu'], seeds)}\n(structures: mean "
                 f"over seeds; PEARL: rolling mean of {LAST_EPISODES} posterior-z episodes, "
                 "each seed thin, the mean over seeds thick)", fontsize=9)
    return palette.save(fig, path, dpi=110)


def main(runs_root: Path, true_root: Path, out: Path, pearl_root: Path | None = None) -> None:
    """Write the report's files into ``out`` from the protocol's runs under ``runs_root`` and,
    where those folders hold finished runs, the true-reward and PEARL runs; print its tables."""
    runs = complete_seeds(finished(runs_root))
    if not runs:
        raise SystemExit("no seed of the protocol has finished all four structures yet")
    if problems := protocol_problems(runs):
        raise SystemExit("not the protocol's runs:\n" + "\n".join(problems))
    summaries = [json.loads(RunDir(d).summary.read_text()) for d in runs]
    seeds = sorted({claims.seed_of(RunDir(d)) for d in runs})
    tests = claims.protocol_verdicts(runs)
    values = claims.collect(runs, "oracle_fraction")  # (read once: it parses every run)
    pairs = [pair_interval(values[t["metric"]], t["a"], t["b"]) for t in tests]
    groups = grouped(runs)
    last_rounds = {structure: {claims.seed_of(rd): mean_and_last_round(rd)[1] for rd in rds}
                   for structure, rds in groups.items()}
    md = verdict_markdown(tests, pairs, metric_table(runs), last_rounds, seeds,
                          {s.get("commit", "?") for s in summaries},
                          {claims.seed_of(RunDir(d)): s.get("cpu", "?")
                           for d, s in zip(runs, summaries)})
    (out / "verdicts.md").write_text(md)
    (out / "verdicts.json").write_text(json.dumps(
        {"seeds": seeds, "decided": decided(seeds), "seeds_required": list(range(SEEDS)),
         "comparisons": tests}, indent=1, default=float) + "\n")
    plot_curves(groups, out / "learning_curves.png",
                "The protocol: " + palette.describe("cartpole-swingup", ["cpu"], seeds,
                                                    "the protocol's budget"))
    print(md)
    true_runs = finished(true_root) if true_root.is_dir() else []
    if true_runs:
        tr = true_reward_report(runs, true_runs)
        (out / "true_reward.md").write_text(tr)
        true_groups = grouped(true_runs)
        tr_seeds = {claims.seed_of(rd) for rds in true_groups.values() for rd in rds}
        plot_curves({s: [rd for rd in rds if claims.seed_of(rd) in tr_seeds]
                     for s, rds in groups.items() if s in true_groups},
                    out / "true_reward.png", "Learned (solid) and true (dashed) reward: "
                    + palette.describe("cartpole-swingup", ["cpu"], tr_seeds,
                                      "the protocol's budget"),
                    dashed=true_groups)
        print(tr)
    pearl_runs = finished(pearl_root) if pearl_root and pearl_root.is_dir() else []
    if pearl_runs:
        print(pearl_report(runs, pearl_runs, out))


def cli(argv: list[str] | None = None) -> None:
    """The command line: ``argv`` as after ``python scripts/protocol_report.py`` (default: the
    process's arguments)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=Path, default=STUDY / "runs", metavar="DIR",
                   help="the protocol's runs (default: docs/results/protocol/runs)")
    p.add_argument("--true-reward-runs", type=Path, default=STUDY / "true_reward_runs",
                   metavar="DIR", help="the true-reward runs (default: "
                   "docs/results/protocol/true_reward_runs)")
    p.add_argument("--pearl-runs", type=Path, default=STUDY / "pearl_runs", metavar="DIR",
                   help="the PEARL runs (default: docs/results/protocol/pearl_runs)")
    p.add_argument("--out", type=Path, default=STUDY, metavar="DIR",
                   help="where the report's files are written (default: docs/results/protocol)")
    a = p.parse_args(argv)
    main(a.runs, a.true_reward_runs, a.out, a.pearl_runs)


if __name__ == "__main__":
    cli()
