"""The claims' analysis on run directories written as a fit and ``evaluate`` write them."""

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from ghp_pyro import claims, scores

TRAIN = ["a=0", "a=1", "a=2"]
WEAK = ["a=0,b=1", "a=1,b=0"]
HOLDOUT = ["goal=0.5"]


def write_run(root, structure, seed, train, weak, holdout, rounds=3):
    """A run directory: ``train`` maps a task to its return in every round (plus the round
    index, so the curve rises), ``weak`` / ``holdout`` to the first test episode's return."""
    d = root / f"{structure}_seed{seed}"
    (d / "adapt").mkdir(parents=True)
    (d / "config.yaml").write_text(f"structure: {structure}\nseed: {seed}\n")
    lines = [{"episode": i, "phase": "random", "task": t, "return": 99.0, "oracle_fraction": 1}
             for i, t in enumerate(TRAIN)]
    for r in range(rounds):
        lines += [{"episode": len(lines), "phase": "train", "task": t, "return": train[t] + r,
                   "oracle_fraction": (train[t] + r) / 100} for t in TRAIN]
    for i, m in enumerate(lines):
        m["total_steps"] = 10 * (i + 1)
    (d / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in lines))
    for split, values in (("eval_weak", weak), ("eval_holdout", holdout)):
        (d / "adapt" / split).mkdir()
        episodes = [{"episode": e, "phase": "adapt", "task": t, "return": v + 50 * e,
                     "oracle_fraction": None} for t, v in values.items() for e in range(2)]
        (d / "adapt" / split / "metrics.jsonl").write_text(
            "".join(json.dumps(m) + "\n" for m in episodes))
        (d / "adapt" / split / "summary.json").write_text("{}")  # it finished
    return d


@pytest.fixture
def runs(tmp_path):
    dirs = []
    for seed in range(3):
        dirs += [
            # structured: best everywhere; specialist: the worst learner; generalist: weakest
            # at test time; joint: ties the generalist on the holdout task.
            write_run(tmp_path, "structured", seed, {t: 30 + seed for t in TRAIN},
                      {t: 20 + seed for t in WEAK}, {HOLDOUT[0]: 15}),
            write_run(tmp_path, "joint", seed, {t: 25 + i for i, t in enumerate(TRAIN)},
                      {t: 18 for t in WEAK}, {HOLDOUT[0]: 5 + seed}),
            write_run(tmp_path, "generalist", seed, {t: 12 for t in TRAIN},
                      {t: 4 for t in WEAK}, {HOLDOUT[0]: 5 + (seed - 1) * 2}),
            write_run(tmp_path, "specialist", seed, {t: 5 + seed for t in TRAIN},
                      {t: 1 for t in WEAK}, {HOLDOUT[0]: 1}),
        ]
    return dirs


def test_values_are_per_seed_and_task_first_episode_and_mean_over_rounds(runs):
    values = claims.collect(runs)
    assert values["train_mean"]["structured"][1, "a=2"] == pytest.approx(31 + 1)  # rounds 0-2
    assert values["train_final"]["joint"][0, "a=1"] == 26 + 2
    assert values["weak_first"]["generalist"] == {(s, t): 4 for s in range(3) for t in WEAK}
    assert len(values["holdout_first"]["joint"]) == 3
    fractions = claims.collect(runs, "oracle_fraction")
    assert fractions["train_final"]["structured"][2, "a=0"] == pytest.approx(0.34)
    assert fractions["weak_first"] == {"structured": {}, "joint": {}, "generalist": {},
                                       "specialist": {}}  # no oracle on those lines


def test_a_task_whose_oracle_failed_has_no_fraction_even_in_lines_written_before(runs):
    run = runs[0]  # structured, seed 0; its lines were scored against every oracle
    (run / "oracle.json").write_text(json.dumps({
        "a=1|100|0.0|abc": 0.0178,  # failed
        "a=2|100|0.0|def": 80.0,
        # a switched schedule's oracle on a=0 scores only its switched episodes
        "a=0|100|0.0|a=2|ghi": {"return": 0.0, "return_before_switch": 0.0,
                                "return_after_switch": 0.0}}))
    fractions = claims.collect(runs, "oracle_fraction")["train_final"]["structured"]
    assert (0, "a=1") not in fractions and (1, "a=1") in fractions
    assert (0, "a=0") in fractions
    assert fractions[0, "a=2"] == pytest.approx(0.32)
    assert scores.fraction(40.8, 0.0178) is None  # new lines: the same cut-off
    assert scores.fraction(40.8, 80.0) == pytest.approx(0.51)


def test_verdicts_follow_the_paired_intervals(runs):
    out = claims.report(runs)
    got = {(c["metric"], c["a"], c["b"]): c for c in out["return"]["comparisons"]}
    assert got["train_mean", "structured", "specialist"]["verdict"] == "holds"
    assert got["train_mean", "joint", "generalist"]["mean"] == pytest.approx(14)
    assert got["weak_first", "joint", "generalist"]["n"] == 3 * len(WEAK)
    assert got["holdout_first", "structured", "joint"]["verdict"] == "holds"
    assert claims.evaluate_claims(runs)["table"]["holdout_first"]["joint"]["mean"] == 6
    assert claims.verdict(-1.0, 2.0) == "inconclusive" and claims.verdict(-3, -1) == "reversed"
    flipped = [d for d in runs if "specialist" not in d.name]
    for d in runs:
        if "specialist" in d.name:  # the Specialist now learns fastest
            lines = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines()]
            for m in lines:
                m["return"] += 100
            (d / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in lines))
            flipped.append(d)
    got = {(c["metric"], c["a"], c["b"]): c
           for c in claims.report(flipped)["return"]["comparisons"]}
    assert got["train_mean", "joint", "specialist"]["verdict"] == "reversed"
    assert "oracle_fraction" in claims.report(runs)  # the training lines have oracle fractions
    text = claims.markdown(out)
    assert "| transfer | train_mean | structured - specialist |" in text and "holds" in text


def test_curves_are_per_round_and_test_episode_means_over_seeds_and_tasks(runs):
    out = claims.report(runs)
    train = out["return"]["curves"]["train"]
    # structured: 30 + seed + round, over seeds 0-2 and the three tasks
    assert [p["mean"] for p in train["structured"]] == pytest.approx([31, 32, 33])
    assert [p["n"] for p in train["structured"]] == [9, 9, 9]
    weak = out["return"]["curves"]["eval_weak"]
    assert [p["mean"] for p in weak["structured"]] == pytest.approx([21, 71])  # + 50 a episode
    assert out["oracle_fraction"]["curves"]["eval_holdout"]["joint"] == []  # no oracle there
    text = claims.markdown(out)
    assert "### Return per round (training tasks): mean over (seed, task) pairs" in text
    assert "| structured | 31.00 | 32.00 | 33.00 |" in text
    assert "| structured | 21.00 | 71.00 |" in text
    assert "Oracle fraction per test episode" not in text  # no oracle fractions to tabulate


def test_whole_seeds_as_units_is_the_conservative_interval(runs):
    # 40 tasks per seed; one seed helps, the other hurts: the pairs' interval clears 0 but
    # two seeds cannot tell
    diff = {(s, f"t{i}"): 1.0 if s == 0 else -0.5 for s in (0, 1) for i in range(40)}
    pairs = claims._stat(np.array(list(diff.values())))
    assert claims.verdict(pairs["lo"], pairs["hi"], pairs["n"]) == "holds"
    lo, hi, seeds = claims.seed_interval(diff)
    # seed means 1 and -0.5: 0.25 +- t(1 df) 12.706 x standard error 0.75
    assert seeds == 2 and (lo, hi) == pytest.approx((0.25 - 9.5295, 0.25 + 9.5295))
    assert claims.verdict(lo, hi, seeds) == "inconclusive"
    assert claims.verdict(*claims.seed_interval({(0, "t"): 2.0, (0, "u"): 3.0})) == "too few"
    assert claims.verdict(*claims.seed_interval({})) == "missing"

    # in the report: structured 15 against joint 5 + seed on the holdout task
    got = {(c["metric"], c["a"], c["b"]): c for c in claims.report(runs)["return"]["comparisons"]}
    c = got["holdout_first", "structured", "joint"]
    # differences 10, 9, 8 (seeds 0-2): 9 +- t(2 df) 4.303 x 1 / sqrt(3)
    half = 4.303 / np.sqrt(3)
    assert c["seeds"] == 3 and (c["seed_lo"], c["seed_hi"]) == pytest.approx((9 - half, 9 + half))
    assert c["seed_verdict"] == "holds"
    assert "| CI over seeds | seeds | verdict |" in claims.markdown(claims.report(runs))


def test_seed_interval_is_the_t_interval_of_the_seed_means():
    """With equally many tasks per seed, the cluster-robust interval is the t-interval of the
    per-seed means: what a bootstrap over 5 seeds (126 distinct resamples) is too narrow for."""
    g = np.random.default_rng(1)
    seed_means = np.array([0.9, 0.1, 0.6, -0.3, 0.7])
    diff = {(s, f"t{i}"): seed_means[s] + x for s in range(5)
            for i, x in enumerate(g.normal(0, 0.2, 10))}
    per_seed = np.array([np.mean([v for (s, _), v in diff.items() if s == k]) for k in range(5)])
    half = 2.776 * per_seed.std(ddof=1) / np.sqrt(5)
    lo, hi, seeds = claims.seed_interval(diff)
    assert seeds == 5 and (lo, hi) == pytest.approx((per_seed.mean() - half,
                                                     per_seed.mean() + half))
    assert claims.verdict(lo, hi, seeds) == "inconclusive"  # one seed of five reverses it
    assert claims.t_quantile_975(40) == pytest.approx(2.021, abs=1e-3)


def test_plot_prints_both_verdicts(runs, tmp_path):
    from click.testing import CliRunner

    from ghp_pyro.cli.main import main

    r = CliRunner().invoke(main, ["plot", *map(str, runs), "--out", str(tmp_path / "plots")])
    assert r.exit_code == 0, r.output
    line = next(x for x in r.output.splitlines() if "holdout_first structured - joint" in x)
    # the verdict over (seed, task) pairs, then the interval and verdict over seeds
    assert re.search(r": holds; over seeds \[-?[\d.]+, -?[\d.]+\]: holds$", line), line


def test_two_runs_of_one_structure_and_seed_are_refused(runs, tmp_path):
    from click.testing import CliRunner

    from ghp_pyro.cli.main import main
    from ghp_pyro.run_dir import RunError

    # their (seed, task) pairs would replace one another in the comparisons
    with pytest.raises(RunError, match=r"two \w+ runs with seed \d+: .*; pass one run per"):
        claims.report([*runs, runs[0]])
    out = tmp_path / "plots"
    twin = tmp_path / "copy" / runs[0].name
    shutil.copytree(runs[0], twin)
    r = CliRunner().invoke(main, ["plot", *map(str, [*runs, twin]), "--out", str(out)])
    assert r.exit_code == 2 and "pass one run per structure and seed" in r.output
    assert not out.exists()  # refused before any plot is written


def test_plot_refuses_what_it_cannot_draw_in_one_line(runs, tmp_path):
    from click.testing import CliRunner

    from ghp_pyro.cli.main import main

    other_env = tmp_path / "ant" / runs[1].name
    shutil.copytree(runs[1], other_env)
    config = other_env / "config.yaml"
    config.write_text(config.read_text() + "env: direction-ant\n")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "config.yaml").write_text("structure: joint\nseed: 0\n")
    a_file = tmp_path / "a_file"
    a_file.write_text("mine\n")
    for args, message in [
        ([runs[0], runs[0]], "is given twice"),
        ([runs[0], other_env], "runs of different families cannot share a plot: cartpole-swingup"),
        ([empty], "holds no episodes yet"),
        ([runs[0], "--out", a_file], "is a file, not a directory"),
    ]:
        r = CliRunner().invoke(main, ["plot", *map(str, args)])
        assert r.exit_code == 2 and message in r.output, (args, r.output)
        assert len(r.output.strip().splitlines()) == 1
    assert a_file.read_text() == "mine\n"


def test_t_interval_of_a_few_seeds():
    # the sweep table's interval over seeds: mean 3, sd 1.581, t(4 df) 2.776
    mean, lo, hi = claims.t_interval([1.0, 2.0, 3.0, 4.0, 5.0])
    assert (mean, lo, hi) == pytest.approx((3.0, 3.0 - 1.963, 3.0 + 1.963), abs=1e-3)
    assert claims.t_interval([7.0]) == (7.0, 7.0, 7.0)  # a single run: its value


def test_claims_plot_draws_a_comparison_row_with_one_seed_or_many(runs, tmp_path):
    from ghp_pyro.plots import plot_claims

    one_seed = [d for d in runs if d.name.endswith("_seed0")]
    for name, dirs in (("all", runs), ("one", one_seed)):
        report = claims.report(dirs)
        assert {c["seeds"] for c in report["return"]["comparisons"]} == {3 if name == "all" else 1}
        png = plot_claims(report, tmp_path / f"{name}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


def test_t_test_p_values_and_holms_adjustment_match_their_tables():
    for df in (1, 4, 9, 29):  # the t quantile's own two-sided 5%
        assert claims.t_two_sided_p(claims.t_quantile_975(df), df) == pytest.approx(0.05, abs=1e-4)
    assert claims.t_two_sided_p(3.250, 9) == pytest.approx(0.01, abs=1e-4)  # a t table's 99.5%
    assert claims.t_two_sided_p(0.0, 9) == 1.0
    assert claims.holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    # no spread: a certain difference, or (all zero) none at all
    same = claims.seed_test({(s, "t"): 0.2 for s in range(3)})
    none = claims.seed_test({(s, "t"): 0.0 for s in range(3)})
    assert same["p"] == pytest.approx(0.0, abs=1e-12) and none["p"] == 1.0 and none["effect"] == 0


def test_the_protocol_decides_each_comparison_over_seeds_with_holm(runs):
    """Seeds are the units; the Specialist is out of the generalization comparisons."""
    tests = claims.protocol_verdicts(runs, key="return")
    assert len(tests) == 8 and not any(t["b"] == "specialist" and t["claim"] != "transfer"
                                       for t in tests)
    by = {(t["metric"], t["a"], t["b"]): t for t in tests}
    # structured - generalist on the training tasks: 30 + seed against 12, 3 seeds
    t = by["train_mean", "structured", "generalist"]
    assert t["seeds"] == 3 and t["per_seed"] == pytest.approx([18.0, 19.0, 20.0])
    assert t["effect"] == pytest.approx(19.0) and t["verdict"] == "holds"
    # Holm over the 8 comparisons together (holm itself is checked against a table above)
    assert [u["p_holm"] for u in tests] == pytest.approx(claims.holm([u["p"] for u in tests]))
    # structured - generalist on holdout: 12, 10, 8 over the seeds
    t = by["holdout_first", "structured", "generalist"]
    assert t["per_seed"] == pytest.approx([12.0, 10.0, 8.0])
    assert t["p"] == pytest.approx(claims.t_two_sided_p(10.0 / (2.0 / 3**0.5), 2))
    # joint - generalist on the weak tasks: 14 each seed, no spread: holds
    assert by["weak_first", "joint", "generalist"]["verdict"] == "holds"


def test_the_protocol_report_refuses_runs_that_are_not_the_protocols(tmp_path):
    """Another config, or one seed's runs on two CPUs, is named before any table is built."""
    import importlib.util

    here = Path(__file__).parents[1] / "docs" / "results" / "protocol"
    script = Path(__file__).parents[1] / "scripts" / "protocol_report.py"
    spec = importlib.util.spec_from_file_location("protocol_report", script)
    report = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(report)
    runs = []
    for structure in ("joint", "structured"):
        src = here / "runs" / f"cartpole-swingup_{structure}_seed0"
        runs.append(tmp_path / src.name)
        runs[-1].mkdir()
        for name in ("config.yaml", "summary.json"):
            shutil.copy(src / name, runs[-1] / name)
    assert report.protocol_problems(runs) == []
    config = runs[0] / "config.yaml"
    config.write_text(config.read_text().replace("rounds: 16", "rounds: 12"))
    summary = json.loads((runs[1] / "summary.json").read_text())
    (runs[1] / "summary.json").write_text(json.dumps({**summary, "cpu": "Intel Xeon"}))
    problems = report.protocol_problems(runs)
    assert problems[0] == "cartpole-swingup_joint_seed0: loop differ from protocol.yaml"
    assert problems[1].startswith("seed 0: its runs were made on [") and "Intel Xeon" in problems[1]
    assert len(problems) == 2
    assert report.decided(list(range(10))) and not report.decided(list(range(1, 11)))
    # the header names each seed's CPU once seeds ran on more than one
    assert report.machines({0: "AMD EPYC", 1: "AMD EPYC"}) == "AMD EPYC"
    assert (report.machines({s: "AMD EPYC" if s in (0, 1, 2, 5) else "Xeon" for s in range(7)})
            == "AMD EPYC (seeds 0-2, 5), Xeon (seeds 3-4, 6)")
    assert report.machines({0: "Xeon", 1: "AMD EPYC"}) == "Xeon (seed 0), AMD EPYC (seed 1)"
