"""The paper's three kinds of generalization, tested on a set of finished runs.

Perez, Such & Karaletsos (2020), Section 5, compare latent-variable models (joint, structured)
against a Generalist (the same ensembles, no latent) and a Specialist (the Generalist trained
on each task alone) for:

- **transfer**: learning across the training tasks is faster with latents than per task
  (Specialist), and the Generalist does worse than both latent models;
- **weak generalization**: on unseen combinations of seen factor values (``weak`` split), the
  latent models' first-episode return beats the Generalist's;
- **strong generalization**: on unseen factor values (``holdout`` split), the structured model
  does best.

Every value here is per (seed, task) pair: a training task's return in a fit, or a test task's
first-episode return in ``evaluate``. Intervals are 95% bootstrap intervals over those pairs
(seeds and tasks resampled together); a comparison ``a - b`` resamples the pairs both
structures share, so it is paired by seed and task. Because the tasks of a seed share one
model, each comparison also has an interval with whole seeds as the units
(:func:`seed_interval`). A claim *holds* when its interval lies above 0, is *reversed* when it
lies below, and is *inconclusive* otherwise.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from ghp_pyro.files import load_yaml
from ghp_pyro.run_dir import RunDir, RunError, structure_of

#: (metric, what it is): every metric in return and, where an oracle exists, oracle fraction.
METRICS = {
    "train_mean": "training tasks, mean over all planned rounds (area under the learning curve)",
    "train_final": "training tasks, last round",
    "weak_first": "weak split (unseen combinations), first test episode",
    "holdout_first": "holdout split (unseen goal), first test episode",
}

#: (claim, metric, a, b): the claim holds when ``a - b > 0``.
COMPARISONS = (
    ("transfer", "train_mean", "joint", "specialist"),
    ("transfer", "train_mean", "structured", "specialist"),
    ("transfer", "train_mean", "joint", "generalist"),
    ("transfer", "train_mean", "structured", "generalist"),
    ("weak", "weak_first", "joint", "generalist"),
    ("weak", "weak_first", "structured", "generalist"),
    ("strong", "holdout_first", "structured", "joint"),
    ("strong", "holdout_first", "structured", "generalist"),
    ("strong", "holdout_first", "structured", "specialist"),
)

#: The comparisons of ``docs/PROTOCOL.md``: the Specialist meets a test task by learning from
#: scratch, so it is left out of the generalization comparisons (its transfer ones stay).
PROTOCOL_COMPARISONS = tuple(c for c in COMPARISONS
                             if not (c[0] != "transfer" and "specialist" in c[2:]))

#: (phase, what a point is): the curves of :func:`curves`.
CURVES = {
    "train": "round (training tasks)",
    "eval_weak": "test episode (weak split)",
    "eval_holdout": "test episode (holdout split)",
}

Values = dict[tuple[int, str], float]


Series = dict[tuple[int, str], list[float | None]]


def bootstrap_interval(values, n_boot: int = 1000, level: float = 0.95, seed: int = 0):
    """Mean and the ``level`` bootstrap interval of the mean."""
    x = np.asarray(values, dtype=float)
    if len(x) == 0:
        return np.nan, np.nan, np.nan
    rng = np.random.default_rng(seed)
    means = rng.choice(x, size=(n_boot, len(x)), replace=True).mean(1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(x.mean()), float(lo), float(hi)


def seed_of(rd: RunDir) -> int:
    """The run's seed, from its ``config.yaml``."""
    return int(load_yaml(rd.config.read_text())["seed"])


def run_curves(rd: RunDir, key: str = "return") -> dict[str, Series]:
    """Per phase (``train``, ``eval_weak``, ``eval_holdout``), each (seed, task)'s values in
    order: a training task's per round, a test task's per test episode; ``None`` where a line
    has no value (no oracle, or one that failed: :meth:`RunDir.read_scored_metrics`)."""
    seed = seed_of(rd)
    out: dict[str, Series] = {p: defaultdict(list) for p in CURVES}

    def value(m: dict) -> float | None:
        return None if m.get(key) is None else float(m[key])

    for m in rd.read_scored_metrics():
        if m["phase"] == "train":
            out["train"][seed, m["task"]].append(value(m))
    done = rd.adaptations()  # an evaluation killed halfway is left out
    for split in ("eval_weak", "eval_holdout"):
        if split in done:
            for m in sorted(rd.read_scored_metrics(done[split] / "metrics.jsonl"),
                            key=lambda m: m["episode"]):
                out[split][seed, m["task"]].append(value(m))
    return {p: dict(v) for p, v in out.items()}


def run_values(rd: RunDir, key: str = "return") -> dict[str, Values]:
    """Per metric, the run's value for each (seed, task); ``key`` is ``return`` or
    ``oracle_fraction`` (pairs without an oracle are left out)."""
    series = run_curves(rd, key)
    out: dict[str, Values] = {m: {} for m in METRICS}
    for pair, values in series["train"].items():
        values = [v for v in values if v is not None]
        if values:
            out["train_mean"][pair] = float(np.mean(values))
            out["train_final"][pair] = values[-1]
    for metric, split in (("weak_first", "eval_weak"), ("holdout_first", "eval_holdout")):
        for pair, values in series[split].items():
            if values[0] is not None:  # a task's first episode
                out[metric][pair] = values[0]
    return out


def curves(run_dirs: list[Path], key: str = "return") -> dict[str, dict[str, list[dict]]]:
    """Per phase and structure, the mean over (seed, task) pairs of each round (training
    tasks) or test episode (``eval_weak``, ``eval_holdout``), with the number of pairs; a
    pair without a value there (no oracle, a shorter run) is left out of that point."""
    pooled: dict[str, dict[str, list[list]]] = {p: defaultdict(list) for p in CURVES}
    for d in run_dirs:
        rd = RunDir(d)
        for phase, per_pair in run_curves(rd, key).items():
            pooled[phase][structure_of(rd)] += per_pair.values()
    out: dict[str, dict[str, list[dict]]] = {}
    for phase, per in pooled.items():
        out[phase] = {}
        for structure, series in sorted(per.items()):
            length = max(map(len, series), default=0)
            points = [[s[i] for s in series if len(s) > i and s[i] is not None]
                      for i in range(length)]
            while points and not points[-1]:
                points.pop()
            out[phase][structure] = [{"mean": float(np.mean(v)) if v else None, "n": len(v)}
                                     for v in points]
    return out


def collect(run_dirs: list[Path], key: str = "return") -> dict[str, dict[str, Values]]:
    """Per metric and structure, the values of all runs (one entry per (seed, task))."""
    out: dict[str, dict[str, Values]] = {m: defaultdict(dict) for m in METRICS}
    origin: dict[tuple[str, int], Path] = {}
    for d in run_dirs:
        rd = RunDir(d)
        structure = structure_of(rd)
        seed = seed_of(rd)
        if (structure, seed) in origin:  # its pairs would silently replace the other's
            raise RunError(f"two {structure} runs with seed {seed}: {origin[structure, seed]} "
                           f"and {rd.path}; pass one run per structure and seed")
        origin[structure, seed] = rd.path
        for metric, values in run_values(rd, key).items():
            out[metric][structure].update(values)
    return {m: dict(v) for m, v in out.items()}


def _stat(x: np.ndarray) -> dict:
    mean, lo, hi = bootstrap_interval(x)
    return {"mean": mean, "lo": lo, "hi": hi, "n": int(len(x))}


#: two-sided 95% quantiles of Student's t for 1 to 30 degrees of freedom
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
         2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
         2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def t_quantile_975(df: int) -> float:
    """Student's t 97.5% quantile (table to 30 degrees of freedom, Cornish-Fisher beyond)."""
    if df <= len(_T975):
        return _T975[df - 1]
    z = 1.959964
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


def t_interval(values) -> tuple[float, float, float]:
    """Mean and 95% Student-t interval of the mean of a few independent values (e.g. one per
    seed); a single value is its own interval."""
    x = np.asarray(values, dtype=float)
    mean = float(x.mean())
    if len(x) < 2:
        return mean, mean, mean
    half = t_quantile_975(len(x) - 1) * float(x.std(ddof=1)) / np.sqrt(len(x))
    return mean, mean - half, mean + half


def seed_interval(diff: Values) -> tuple[float, float, int]:
    """The 95% interval of the mean paired difference with whole seeds as the units:
    ``(lo, hi, number of seeds)``.

    The tasks of one seed share one trained model, so they are not independent draws. The
    interval is the pooled mean plus or minus Student's t quantile (seeds - 1 degrees of
    freedom) times the cluster-robust standard error (CR1, clusters = seeds), which with
    equally many tasks per seed is the t-interval of the per-seed means. With 4 or 5 seeds a
    percentile bootstrap over seeds would be too narrow (it has 35 or 126 distinct resamples
    and ignores the t quantile's width: about 0.6 of this interval's).
    """
    seeds = sorted({s for s, _ in diff})
    if not seeds:
        return np.nan, np.nan, 0
    values = np.array(list(diff.values()))
    mean = values.mean()
    if len(seeds) == 1:  # no spread to estimate: its verdict is "too few"
        return float(mean), float(mean), 1
    residual_sums = np.array([sum(v - mean for (s, _), v in diff.items() if s == k)
                              for k in seeds])
    g = len(seeds)
    se = np.sqrt(g / (g - 1) * np.sum(residual_sums**2)) / len(values)
    half = t_quantile_975(g - 1) * se
    return float(mean - half), float(mean + half), g


def t_two_sided_p(t: float, df: int) -> float:
    """Two-sided p-value of Student's t statistic ``t`` with ``df`` degrees of freedom:
    ``I_x(df / 2, 1 / 2)`` at ``x = df / (df + t^2)``, the regularized incomplete beta by its
    continued fraction (Lentz's method)."""
    if not np.isfinite(t):
        return 0.0
    x, a, b = df / (df + t * t), df / 2.0, 0.5
    if x >= 1.0:
        return 1.0
    front = np.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
                   + a * np.log(x) + b * np.log1p(-x)) / a
    tiny, c, d = 1e-300, 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    f = d
    for m in range(1, 300):
        for numerator in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
                          -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1.0 + numerator * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + numerator / c
            c = c if abs(c) > tiny else tiny
            f *= c * d
        if abs(c * d - 1.0) < 1e-12:
            break
    return float(min(1.0, front * f))


def holm(pvalues: list[float]) -> list[float]:
    """Holm's step-down adjustment of ``pvalues`` (family-wise error), in their order."""
    m = len(pvalues)
    order = sorted(range(m), key=lambda i: pvalues[i])
    adjusted, running = [0.0] * m, 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * pvalues[i]))
        adjusted[i] = running
    return adjusted


def seed_test(diff: Values) -> dict:
    """The paired difference with seeds as the units: each seed's mean over its tasks, their
    mean (``effect``), 95% t-interval (``lo``, ``hi``) and two-sided t-test p-value."""
    seeds = sorted({s for s, _ in diff})
    per_seed = [float(np.mean([v for (s, _), v in diff.items() if s == k])) for k in seeds]
    if len(per_seed) < 2:
        effect = per_seed[0] if per_seed else np.nan
        return {"effect": effect, "lo": effect, "hi": effect, "p": np.nan, "seeds": len(seeds),
                "per_seed": per_seed}
    effect, lo, hi = t_interval(per_seed)
    sd = float(np.std(per_seed, ddof=1))
    if sd > 0:
        t = effect / (sd / np.sqrt(len(per_seed)))
    else:  # every seed the same difference: certain, unless it is no difference at all
        t = np.copysign(np.inf, effect) if effect != 0 else 0.0
    return {"effect": effect, "lo": lo, "hi": hi, "p": t_two_sided_p(t, len(per_seed) - 1),
            "seeds": len(seeds), "per_seed": per_seed}


def holm_verdicts(tests: list[dict], level: float = 0.05) -> list[str]:
    """The protocol's rule (``docs/PROTOCOL.md``): a comparison *holds* when its
    Holm-adjusted p-value is below ``level`` and its effect is positive, is *reversed* when
    below and negative, *inconclusive* otherwise (fewer than 2 seeds: *too few*). Sets each
    test's ``p_holm``."""
    usable = [i for i, t in enumerate(tests) if t["seeds"] >= 2]
    for i, adjusted in zip(usable, holm([tests[i]["p"] for i in usable])):
        tests[i]["p_holm"] = adjusted
    out = []
    for t in tests:
        if t["seeds"] < 2:
            out.append("too few")
        elif t["p_holm"] < level:
            out.append("holds" if t["effect"] > 0 else "reversed")
        else:
            out.append("inconclusive")
    return out


def verdict(lo: float, hi: float, n: int = 2) -> str:
    """``holds`` when the interval lies above 0; ``too few`` with fewer than 2 values."""
    if n < 1 or np.isnan(lo):
        return "missing"
    if n < 2:
        return "too few"
    return "holds" if lo > 0 else "reversed" if hi < 0 else "inconclusive"


def evaluate_claims(run_dirs: list[Path], key: str = "return") -> dict:
    """Every metric per structure and every comparison of :data:`COMPARISONS`."""
    values = collect(run_dirs, key)
    table = {metric: {s: _stat(np.array(list(v.values()))) for s, v in sorted(per.items())}
             for metric, per in values.items()}
    comparisons = []
    for claim, metric, a, b in COMPARISONS:
        va, vb = values[metric].get(a, {}), values[metric].get(b, {})
        diff = {k: va[k] - vb[k] for k in sorted(set(va) & set(vb))}
        stat = _stat(np.array(list(diff.values())))
        seed_lo, seed_hi, seeds = seed_interval(diff)
        comparisons.append({"claim": claim, "metric": metric, "a": a, "b": b, **stat,
                            "verdict": verdict(stat["lo"], stat["hi"], stat["n"]),
                            "seed_lo": seed_lo, "seed_hi": seed_hi, "seeds": seeds,
                            "seed_verdict": verdict(seed_lo, seed_hi, seeds)})
    return {"key": key, "unit": "(seed, task) pairs", "interval": "95% bootstrap",
            "seed_interval": "95% t-interval over whole seeds (cluster-robust)",
            "metrics": METRICS, "table": table, "comparisons": comparisons,
            "curves": curves(run_dirs, key)}


def report(run_dirs: list[Path]) -> dict:
    """:func:`evaluate_claims` in returns, and in oracle fractions where any run has them."""
    out = {"return": evaluate_claims(run_dirs, "return")}
    fractions = evaluate_claims(run_dirs, "oracle_fraction")
    if any(row["n"] for per in fractions["table"].values() for row in per.values()):
        out["oracle_fraction"] = fractions
    return out


def _fmt(stat: dict, fmt: str) -> str:
    if not stat["n"]:
        return "-"
    return f"{stat['mean']:{fmt}} [{stat['lo']:{fmt}}, {stat['hi']:{fmt}}]"


def markdown(claims: dict) -> str:
    """Tables of the metrics and of the claims' comparisons."""
    text = []
    for key, part in claims.items():
        fmt = ".3f" if key == "oracle_fraction" else ".2f"
        structures = sorted({s for per in part["table"].values() for s in per})
        text += [f"### Per structure ({key.replace('_', ' ')}; mean [95% bootstrap interval] "
                 "over (seed, task) pairs)", "",
                 "| metric | " + " | ".join(structures) + " |",
                 "|---|" + "---|" * len(structures)]
        for metric, per in part["table"].items():
            cells = [_fmt(per[s], fmt) if s in per else "-" for s in structures]
            text.append(f"| {metric} | " + " | ".join(cells) + " |")
        text += ["", f"### Claims ({key.replace('_', ' ')}; paired difference a - b)", "",
                 "| claim | metric | a - b | difference [95% CI] | pairs | verdict "
                 "| CI over seeds | seeds | verdict |",
                 "|---|---|---|---|---|---|---|---|---|"]
        for c in part["comparisons"]:
            by_seed = ("-" if not c["seeds"] else
                       f"[{c['seed_lo']:{fmt}}, {c['seed_hi']:{fmt}}]")
            text.append(f"| {c['claim']} | {c['metric']} | {c['a']} - {c['b']} | "
                        f"{_fmt(c, fmt)} | {c['n']} | {c['verdict']} | {by_seed} | "
                        f"{c['seeds']} | {c['seed_verdict']} |")
        text += ["", "The first interval resamples (seed, task) pairs; the second has whole seeds "
                 "as its units (the tasks of a seed share its model): a t-interval with "
                 "seeds - 1 degrees of freedom around the same mean, cluster-robust.", ""]
        text += _curve_tables(part.get("curves", {}), key, fmt)
    return "\n".join(text)


def _curve_tables(per_phase: dict, key: str, fmt: str) -> list[str]:
    text = []
    for phase, per in per_phase.items():
        length = max((len(points) for points in per.values()), default=0)
        if not length:
            continue
        point = CURVES[phase]
        name = key.replace("_", " ").capitalize()
        text += [f"### {name} per {point}: mean over (seed, task) pairs", "",
                 "| structure | " + " | ".join(str(i + 1) for i in range(length)) + " |",
                 "|---|" + "---|" * length]
        for structure, points in per.items():
            cells = ["-" if p["mean"] is None else format(p["mean"], fmt) for p in points]
            cells += ["-"] * (length - len(points))
            text.append(f"| {structure} | " + " | ".join(cells) + " |")
        text.append("")
    return text


def protocol_verdicts(run_dirs: list[Path], key: str = "oracle_fraction") -> list[dict]:
    """The comparisons of ``docs/PROTOCOL.md`` decided by its rule: per comparison the
    per-seed paired differences, their mean (the effect, in ``key``'s units), 95% t-interval
    over seeds, the paired t-test's p-value and its Holm adjustment over all comparisons,
    and the verdict (:func:`holm_verdicts`)."""
    values = collect(run_dirs, key)
    tests = []
    for claim, metric, a, b in PROTOCOL_COMPARISONS:
        va, vb = values[metric].get(a, {}), values[metric].get(b, {})
        diff = {k: va[k] - vb[k] for k in sorted(set(va) & set(vb))}
        tests.append({"claim": claim, "metric": metric, "a": a, "b": b, **seed_test(diff)})
    for test, v in zip(tests, holm_verdicts(tests)):
        test["verdict"] = v
    return tests
