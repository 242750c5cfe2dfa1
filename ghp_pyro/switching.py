"""Online re-adaptation: a task's hidden parameters change while the agent acts.

The paper's test tasks stay put for a whole test (Perez, Such, Karaletsos, AAAI 2020,
Section 4); its didactic example moves the goal between episodes, and only the goal's latent
should follow. Here a :class:`Schedule` changes named factors of a test task at a step of an
episode (``--switch [EPISODE@]STEP:factor=value,...``), and the adapter may handle a change:

- ``continue`` (the default, the baseline): keep adapting on all data, as without a change;
- ``reset``: on a detected change, put every test latent back at its prior and adapt on the
  data since the change;
- ``factor``: the structured model's re-adaptation: the suspected factors' test latents go
  back to the prior, the others keep their posterior, and adaptation continues on the data
  since the change.

Two detectors (``--detector``):

- ``cusum`` (:class:`BayesFactorDetector`, the default): at each adaptation round, the
  transitions not yet adapted on are scored under two hypotheses, their predictive
  log-likelihood when a factor's latent is drawn afresh from its prior against when every
  latent comes from the current guide (TS-infinity's members and latent samples, each kept
  along the window, log-mean-exp over them); a CUSUM of that log Bayes factor per factor
  alarms when one passes the threshold (in nats), and suspects the factor with the largest
  sum (Page's CUSUM, Biometrika 1954, on the likelihood ratio); the change is dated to where
  that sum last left zero.
- ``nll`` (:class:`ChangeDetector`, kept to compare): per net, the latest window's
  predictive NLL under the current posterior against the transitions since the last change,
  in standard errors of the latter; the suspected factors are those whose latents feed
  exactly the nets that degraded (a factor feeding both nets, like the cartpole's pole
  length, only when both do).

Per-factor handling needs one latent site per factor (a ``<factor>_values`` plate, as the
structured model's and user structures written that way); the joint model has one latent per
task, so only ``reset`` applies to it.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from ghp_pyro.buffer import Context, ReplayBuffer
from ghp_pyro.change_detectors import (  # noqa: F401  (re-exported)
    DETECTOR_SAMPLES,
    NETS,
    BayesFactorDetector,
    ChangeDetector,
    slice_buffer,
    suspects,
)
from ghp_pyro.config import DETECTORS, ON_CHANGE, AdaptConfig, ConfigError
from ghp_pyro.envs.families import Task, TaskFamily
from ghp_pyro.scores import fraction, rounded
from ghp_pyro.structure import Structure

#: Each detector's default threshold: standard errors (``nll``), nats (``cusum``).
DEFAULT_THRESHOLDS = {"nll": AdaptConfig.change_threshold, "cusum": AdaptConfig.cusum_threshold}
#: The detector of a schedule that names none.
DEFAULT_DETECTOR = AdaptConfig.detector
#: The ``cusum`` detector's defaults: its drift (nats per transition) and first episode.
DEFAULT_DRIFT, DEFAULT_FROM_EPISODE = AdaptConfig.cusum_drift, AdaptConfig.cusum_from_episode


@dataclass(frozen=True)
class Switch:
    """At ``step`` steps into an episode (``episode``: that one, 0-based; ``None``: every
    episode) the task's factors ``changes`` take new values; the others keep theirs."""

    step: int
    changes: tuple[tuple[str, Any], ...]
    episode: int | None = None

    def applies(self, episode: int) -> bool:
        return self.episode is None or self.episode == episode

    def task_after(self, family: TaskFamily, task: Task) -> Task:
        values = {**task.as_dict(), **dict(self.changes)}
        return Task(tuple((f.name, values[f.name]) for f in family.factors))

    def __str__(self) -> str:
        where = "" if self.episode is None else f"{self.episode + 1}@"
        return f"{where}{self.step}:" + ",".join(f"{k}={v}" for k, v in self.changes)


_SWITCH = re.compile(r"^\s*(?:(\d+)\s*@\s*)?(\d+)\s*:\s*(.+)$")


def parse_switch(text: str, family: TaskFamily, episode_steps: int) -> Switch:
    """A :class:`Switch` from ``[EPISODE@]STEP:factor=value[,factor=value]`` (``EPISODE``
    counts from 1); one-line :class:`ConfigError` for what does not fit the family."""
    m = _SWITCH.match(text)
    if not m:
        raise ConfigError(f"--switch {text!r}: expected [EPISODE@]STEP:factor=value,... "
                          "like 50:goal_x=1.0 or 2@50:goal_x=1.0")
    episode, step = (int(m.group(1)) if m.group(1) else None), int(m.group(2))
    if episode is not None and episode < 1:
        raise ConfigError(f"--switch {text!r}: episodes count from 1")
    if not 1 <= step < episode_steps:
        raise ConfigError(f"--switch {text!r}: step {step} is not inside an episode of "
                          f"{episode_steps} steps (valid: 1 to {episode_steps - 1})")
    names = [f.name for f in family.factors]
    changes = {}
    for part in m.group(3).split(","):
        name, eq, raw = part.partition("=")
        name, raw = name.strip(), raw.strip()
        if not eq or name not in names:
            raise ConfigError(f"--switch {text!r}: unknown factor {name!r}; valid: "
                              f"{', '.join(names)}")
        factor = family.factor(name)
        value = next((v for v in factor.all_values if str(v) == raw
                      or _same_number(v, raw)), None)
        if value is None:
            raise ConfigError(f"--switch {text!r}: {name} has no value {raw!r}; valid: "
                              f"{', '.join(map(str, factor.all_values))}")
        changes[name] = value
    return Switch(step, tuple(changes.items()), None if episode is None else episode - 1)


def _same_number(value: Any, raw: str) -> bool:
    try:
        return isinstance(value, (int, float)) and math.isclose(float(raw), float(value))
    except ValueError:
        return False


@dataclass(frozen=True)
class Schedule:
    """The changes a test meets, and how the adapter handles them.

    :param switches: the scheduled changes.
    :param on_change: ``continue``, ``reset`` or ``factor`` (see the module docstring).
    :param detector: ``cusum`` (the default) or ``nll`` (see the module docstring).
    :param threshold: ``nll``: a net degrades when the mean negative log-likelihood of the
        latest window exceeds that of the transitions since the last change by this many
        standard errors (both under the current posterior); ``cusum``: an alarm when a
        factor's cumulative log Bayes factor passes this many nats. Default: the detector's
        (:data:`DEFAULT_THRESHOLDS`).
    :param window: ``nll``'s transitions per window (default: the adaptation interval).
    :param drift: ``cusum``'s nats per transition taken off each look's log Bayes factor.
    :param from_episode: ``cusum`` looks from this episode of a task on (from 1).
    """

    switches: tuple[Switch, ...] = ()
    on_change: str = "continue"
    threshold: float | None = None
    window: int | None = None
    detector: str = DEFAULT_DETECTOR
    drift: float = DEFAULT_DRIFT
    from_episode: int = DEFAULT_FROM_EPISODE

    def __post_init__(self) -> None:
        if self.on_change not in ON_CHANGE:
            raise ConfigError(f"unknown on_change {self.on_change!r}; valid: "
                              f"{', '.join(ON_CHANGE)}")
        if self.detector not in DETECTORS:
            raise ConfigError(f"unknown detector {self.detector!r}; valid: "
                              f"{', '.join(DETECTORS)}")
        if self.threshold is None:
            object.__setattr__(self, "threshold", DEFAULT_THRESHOLDS[self.detector])
        if not self.threshold > 0:
            raise ConfigError(f"change_threshold must be > 0, got {self.threshold!r}")
        if not self.drift >= 0:
            raise ConfigError(f"cusum_drift must be >= 0, got {self.drift!r}")
        if not (isinstance(self.from_episode, int) and self.from_episode >= 1):
            raise ConfigError(f"cusum_from_episode must be an episode from 1, got "
                              f"{self.from_episode!r}")

    @property
    def is_plain(self) -> bool:
        """No switch and no change handling: the plain adaptation."""
        return not self.switches and self.on_change == "continue"

    def name(self) -> str:
        """The schedule in a directory name, e.g. ``switch-2@50-goal_x-1.0_factor`` (then
        ``_nll`` for a detector other than the default, and ``_threshold-3`` where the
        threshold is not the detector's default)."""
        parts = [f"switch-{s}".replace(":", "-").replace("=", "-").replace(",", "_")
                 for s in self.switches]
        parts.append(self.on_change)
        if self.detector != DEFAULT_DETECTOR:
            parts.append(self.detector)
        if self.threshold != DEFAULT_THRESHOLDS[self.detector]:
            parts.append(f"threshold-{self.threshold:g}")
        if self.detector == "cusum" and self.drift != DEFAULT_DRIFT:
            parts.append(f"drift-{self.drift:g}")
        if self.detector == "cusum" and self.from_episode != DEFAULT_FROM_EPISODE:
            parts.append(f"from-{self.from_episode}")
        return "_".join(parts)

    def switch_in(self, episode: int) -> Switch | None:
        """The (first) switch of ``episode``, if any."""
        return next((s for s in self.switches if s.applies(episode)), None)


def factor_sites(structure: Structure) -> dict[str, list[str]]:
    """Each factor's test-time latent sites: those under its ``<factor>_values`` plate."""
    names = {f"{f.name}_values": f.name for f in structure.family.factors}
    out: dict[str, list[str]] = {}
    for site, node in structure.test_guide.prototype_trace.iter_stochastic_nodes():
        for frame in node["cond_indep_stack"]:
            if frame.name in names:
                out.setdefault(names[frame.name], []).append(site)
    return out


def recovery_steps(rewards: list[float], switch_step: int, window: int = 10,
                   level: float = 0.9) -> int | None:
    """Steps after ``switch_step`` until the per-step reward is back to the agent's own level
    before the switch: the first ``k`` from which the mean reward over the next ``window``
    steps reaches ``level`` times the mean over the ``window`` steps before the switch
    (``None``: not within the episode; 0: the switch cost nothing)."""
    r = np.asarray(rewards, dtype=float)
    before = r[max(0, switch_step - window): switch_step]
    if len(before) == 0:
        return None
    target = level * before.mean()
    for k in range(0, len(r) - switch_step - window + 1):
        if r[switch_step + k: switch_step + k + window].mean() >= target:
            return k
    return None


class ChangeHandling:
    """What the adapter does about changes, for every test task met together: detection
    (:class:`ChangeDetector`, one per task), the resets of :class:`Schedule`'s ``on_change``,
    the data each round adapts on, and the detections of each episode.

    :param model: the test-time model (its latents are inferred: a structure's Adapter).
    :param contexts: each test task's context.
    :param schedule: the changes and how to handle them.
    :param every: steps between adaptation rounds (the default window).
    :param seeds: each task's seed of the ``cusum`` detector's draws.
    """

    def __init__(self, model: Any, contexts: list[Context], schedule: Schedule,
                 every: int, seeds: list[int] | None = None) -> None:
        self.schedule = schedule
        adapter = getattr(model, "adapter", None)
        if adapter is None:
            if schedule.on_change != "continue":
                raise ConfigError(f"--on-change {schedule.on_change} resets test latents; this "
                                  "run learns fresh models at test time (the specialist): use "
                                  "--on-change continue")
            self.structure = None
        else:
            self.structure = adapter.structure
        self.adapter = adapter
        self.window = schedule.window or every
        self.sites = factor_sites(self.structure) if self.structure is not None else {}
        if schedule.on_change == "factor" and not self.sites:
            raise ConfigError(
                "--on-change factor resets the latents of the factors that changed, and this "
                "structure has none per factor (no <factor>_values plates; the joint model has "
                "one latent per task): use --on-change reset")
        has_latents = self.structure is not None and self.structure.has_latents
        seeds = list(range(len(contexts))) if seeds is None else seeds
        if has_latents and schedule.detector == "cusum":
            every_site = [name for name, _ in
                          self.structure.test_guide.prototype_trace.iter_stochastic_nodes()]
            hypotheses = dict(self.sites) or {"all": every_site}  # (one latent per task)
            self.detectors = [BayesFactorDetector(self.structure, c, hypotheses,
                                                  schedule.threshold, seed, schedule.drift,
                                                  schedule.from_episode - 1)
                              for c, seed in zip(contexts, seeds)]
        else:
            self.detectors = [ChangeDetector(self.structure, c, schedule.threshold, self.window)
                              if has_latents else None for c in contexts]
        self.data_from = [0] * len(contexts)
        self.detections: list[list[dict]] = [[] for _ in contexts]

    def before_round(self, so_far: dict[int, ReplayBuffer], episode: int, step: int
                     ) -> dict[int, ReplayBuffer]:
        """Check each task's latest window; on a change, reset what ``on_change`` says; return
        the data each task adapts on this round."""
        out = {}
        for i, data in so_far.items():
            detector = self.detectors[i]
            scored = len(detector.scores) if detector is not None else 0
            found = self._detect(detector, data, episode)
            if detector is not None and len(detector.scores) > scored:
                detector.scores[-1].update(episode=episode, step=step)
            if found is not None:
                suspected, start, record = found
                reset = self._reset(i, suspected)
                if self.schedule.on_change != "continue":
                    self.data_from[i] = start
                self.detections[i].append({"episode": episode, "step": step, **record,
                                           "reset": reset})
            out[i] = slice_buffer(data, self.data_from[i]) if self.data_from[i] else data
        return out

    def _detect(self, detector: Any, data: ReplayBuffer, episode: int
                ) -> tuple[list[str], int, dict] | None:
        """A change in ``data``: the suspected factors, where the change began (a transition
        index) and what the detection line records; ``None``: no change."""
        if isinstance(detector, BayesFactorDetector):
            alarm = detector.look(data, episode)
            if alarm is None:
                return None
            suspect, began = alarm
            return ([suspect] if suspect in self.sites else []), began, {"factor": suspect}
        degraded = detector.degraded(data) if detector is not None else set()
        if not degraded:
            return None
        detector.since = len(data) - self.window  # the window where it showed
        suspected = suspects(self.structure.family, degraded)
        return suspected, detector.since, {"nets": sorted(degraded)}

    def _reset(self, index: int, factors: list[str]) -> list[str]:
        mode = self.schedule.on_change
        if mode == "continue":
            return []
        if mode == "reset" or not self.sites:
            sites = [name for name, _ in
                     self.structure.test_guide.prototype_trace.iter_stochastic_nodes()]
        else:
            sites = [site for f in factors for site in self.sites.get(f, [])]
        if sites:
            self.adapter.reset_sites(sites, index)
        return sites

    def episode_metrics(self, index: int, episode: int, played: Any, switch: Switch | None,
                        family: TaskFamily, task: Task, oracle: dict | None = None) -> dict:
        """The schedule's part of an episode's metrics line (``oracle``: the oracle's episode
        on the switched schedule, :func:`~ghp_pyro.oracle.oracle_episodes`, where known)."""
        found = [d for d in self.detections[index] if d["episode"] == episode]
        if switch is not None and switch.task_after(family, task) == task:
            switch = None  # it names the task's own values: nothing changed
        line: dict[str, Any] = {"switch": None if switch is None else str(switch),
                                "on_change": self.schedule.on_change}
        if switch is not None:
            r = played.reward
            line["switched_to"] = str(switch.task_after(family, task))
            line["return_before_switch"] = round(float(sum(r[: switch.step])), 4)
            line["return_after_switch"] = round(float(sum(r[switch.step:])), 4)
            line["recovery_steps"] = recovery_steps(r, switch.step)
            if oracle is not None and "return_after_switch" in oracle:
                line["oracle_return_after_switch"] = round(oracle["return_after_switch"], 4)
                line["oracle_fraction_after_switch"] = rounded(fraction(
                    line["return_after_switch"], oracle["return_after_switch"]))
        for d in found:  # a detection before the switch, or without one, is false
            d["after_switch"] = switch is not None and d["step"] > switch.step
        line["detections"] = [{k: v for k, v in d.items() if k != "episode"} for d in found]
        detector = self.detectors[index]
        # each round's standardized NLL increase per net (what the threshold is compared with)
        line["change_scores"] = [] if detector is None else [
            {k: v for k, v in sc.items() if k not in ("episode", "transitions")}
            for sc in detector.scores if sc.get("episode") == episode]
        return line


def switch_step(line: dict) -> int:
    """The step of the switch an episode's metrics line records (``line["switch"]``)."""
    return int(line["switch"].split("@")[-1].split(":")[0])


def summarize_schedule(schedule: Schedule, lines: list[dict]) -> dict:
    """Over the episodes with a switch: mean returns before and after it, mean steps to
    recover (episodes that never recovered count their remaining steps, a lower bound), and
    the detections, true (after the switch) and false."""
    switched = [m for m in lines if m.get("switch")]
    detections = [d for m in lines for d in m.get("detections", [])]
    out: dict[str, Any] = {"switches": [str(s) for s in schedule.switches],
                           "on_change": schedule.on_change, "detector": schedule.detector,
                           "threshold": schedule.threshold,
                           **({"drift": schedule.drift, "from_episode": schedule.from_episode}
                              if schedule.detector == "cusum" else {}),
                           "window": schedule.window, "switched_episodes": len(switched)}
    if switched:
        def remaining(m: dict) -> int:
            if m["recovery_steps"] is not None:
                return m["recovery_steps"]
            return m["steps"] - switch_step(m)

        out["return_before_switch"] = round(float(np.mean(
            [m["return_before_switch"] for m in switched])), 4)
        out["return_after_switch"] = round(float(np.mean(
            [m["return_after_switch"] for m in switched])), 4)
        out["recovery_steps"] = round(float(np.mean([remaining(m) for m in switched])), 2)
        out["recovered"] = sum(m["recovery_steps"] is not None for m in switched)
        after = [m.get("oracle_fraction_after_switch") for m in switched]
        if all(a is not None for a in after):
            out["oracle_fraction_after_switch"] = round(float(np.mean(after)), 4)
    out["true_detections"] = sum(d.get("after_switch", False) for d in detections)
    out["false_detections"] = len(detections) - out["true_detections"]
    return out


def schedule_for(cfg: Any, family: TaskFamily, switches: tuple[str, ...] = (),
                 on_change: str | None = None, threshold: float | None = None,
                 detector: str | None = None, drift: float | None = None,
                 from_episode: int | None = None) -> Schedule:
    """The :class:`Schedule` of a test: the given switches, handling, detector and its
    settings, else the run's config's (``adapt.switches``, ``adapt.on_change``,
    ``adapt.detector``, ``adapt.change_threshold`` or ``adapt.cusum_threshold``,
    ``adapt.cusum_drift``, ``adapt.cusum_from_episode``)."""
    adapt = getattr(cfg, "adapt", None)
    texts = tuple(switches) or tuple(getattr(adapt, "switches", ()) or ())
    steps = getattr(getattr(cfg, "loop", None), "episode_steps", 10**9)
    given = {"--change-threshold": threshold, "--detector": detector, "--cusum-drift": drift,
             "--cusum-from-episode": from_episode}
    detector = detector or getattr(adapt, "detector", DEFAULT_DETECTOR)
    if threshold is None:
        key = "cusum_threshold" if detector == "cusum" else "change_threshold"
        threshold = getattr(adapt, key, None)
    schedule = Schedule(
        switches=tuple(parse_switch(t, family, steps) for t in texts),
        on_change=on_change or getattr(adapt, "on_change", "continue"),
        threshold=threshold, detector=detector,
        drift=getattr(adapt, "cusum_drift", DEFAULT_DRIFT) if drift is None else drift,
        from_episode=(getattr(adapt, "cusum_from_episode", DEFAULT_FROM_EPISODE)
                      if from_episode is None else from_episode),
    )
    for flag, value in given.items():
        if value is not None and schedule.is_plain:  # a plain test detects nothing
            what = "how" if flag == "--detector" else "when"
            raise ConfigError(f"{flag} sets {what} a change is detected; it needs a "
                              "--switch or --on-change reset|factor")
    return schedule
