"""The reward's log offset on the long pole: ``log(r + 1e-12)`` against the default
``log(r + 1e-6)``, structured model, ``cpu`` preset, 16 rounds, pilot seeds, training tasks.

    python docs/results/reward_offset/report.py BASELINE_DIR VARIANT_DIR

``BASELINE_DIR/sSEED_r16`` are fits at the default (``docs/results/long_fits/runs``);
``VARIANT_DIR/sSEED_r16_log12`` the same seeds with ``model.reward_log_offset: 1e-12``
(``run.sh``). Why: in the committed 16-round fits of pilots 300-302 at the default, rounds
9-16, 27 of the 29 planned episodes stuck below 0.05 of the oracle are the long pole's (0.9 m;
6, 12 and 9 of its 22-24 episodes a seed), and in every stuck episode the planner's predicted
return over its horizon is below 0.01 (``predicted_return_h``): it sees no reward anywhere it
can reach. Of those fits' long-pole transitions 59-68% have a reward below 1e-6 and 46-56%
below 1e-12, against 8-9% below 1e-6 for the short pole (0.5 m). The long pole's tip hangs
1.8 m from the goal, where the reward ``exp(-d^2 / (2 * 0.25^2))`` is about 6e-12 (2e-6 with
the pole level): ``log(r + 1e-6)`` is flat over the lower half of its swing and ranks nothing
there. (The pattern was first seen in the unseen seeds' training tasks; the counts here are
the pilots'.)

The rule, fixed before the variant's runs: ``log12`` becomes the ``cpu`` default if, in every
seed, both its mean oracle fraction over rounds 1-16 and over rounds 14-16 (the planned
episodes of the training tasks) are above the default's. Also printed, not part of the rule:
the mean over rounds 9-16 per pole length, and the paired differences with their 95%
t-interval over seeds.
"""

from __future__ import annotations

import argparse
import re
import statistics
from pathlib import Path

from ghp_pyro.claims import t_interval
from ghp_pyro.run_dir import RunDir

POLES = ("0.5", "0.7", "0.9")


def planned(run: Path) -> list[dict]:
    return [r for r in RunDir(run).read_metrics()  # as the fit scored each episode
            if r["phase"] == "train" and r.get("round") is not None]


def pole_of(task: str) -> str:
    return re.search(r"pole_length=([0-9.]+)", task).group(1)


def describe(run: Path) -> dict[str, float]:
    rows = planned(run)
    per_round: dict[int, list[float]] = {}
    for r in rows:
        if r["oracle_fraction"] is not None:
            per_round.setdefault(r["round"] + 1, []).append(r["oracle_fraction"])
    means = {k: statistics.mean(v) for k, v in per_round.items()}
    out = {"rounds 1-16": statistics.mean(means[k] for k in range(1, 17)),
           "rounds 14-16": statistics.mean(means[k] for k in range(14, 17))}
    for pole in POLES:
        late = [r["oracle_fraction"] for r in rows if r["round"] + 1 >= 9
                and pole_of(r["task"]) == pole and r["oracle_fraction"] is not None]
        out[f"pole {pole}, rounds 9-16"] = statistics.mean(late)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("baseline")
    ap.add_argument("variant")
    args = ap.parse_args()
    pairs = {}
    for run in sorted(Path(args.variant).glob("s*_r16_log12")):
        if not (run / "summary.json").exists():
            continue
        seed = int(re.match(r"s(\d+)_", run.name).group(1))
        base = Path(args.baseline) / f"s{seed}_r16"
        if (base / "summary.json").exists():
            pairs[seed] = (describe(base), describe(run))
    if not pairs:
        raise SystemExit(f"no finished pairs of {args.variant}/sSEED_r16_log12 and "
                         f"{args.baseline}/sSEED_r16")
    keys = list(next(iter(pairs.values()))[0])
    print("| seed | offset | " + " | ".join(keys) + " |")
    print("|---:|---|" + "---:|" * len(keys))
    for seed, (base, var) in pairs.items():
        for name, d in (("1e-6", base), ("1e-12", var)):
            print(f"| {seed} | {name} | " + " | ".join(f"{d[k]:.3f}" for k in keys) + " |")
    print()
    for k in keys:
        diffs = [var[k] - base[k] for base, var in pairs.values()]
        mean = statistics.mean(diffs)
        lo, hi = t_interval(diffs)[1:] if len(diffs) > 1 else (None, None)
        interval = f" [{lo:+.3f}, {hi:+.3f}]" if lo is not None else ""
        print(f"- {k}, 1e-12 - 1e-6: {mean:+.3f}{interval} "
              f"({', '.join(f'{d:+.3f}' for d in diffs)})")
    adopted = all(var[k] > base[k] for base, var in pairs.values()
                  for k in ("rounds 1-16", "rounds 14-16"))
    print(f"\nThe rule ({len(pairs)} seeds): 1e-12 {'becomes' if adopted else 'does not become'} "
          "the default.")


if __name__ == "__main__":
    main()
