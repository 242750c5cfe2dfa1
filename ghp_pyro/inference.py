"""Training and test-time adaptation of a structure with Pyro SVI (Trace_ELBO).

Perez, Such, Karaletsos, AAAI 2020, Section 3.3, Eqs. (loss-joint) and (loss-plated): the
negative ELBO with ``M = 2`` latent samples, minimized over the nets and the guide together
during training; at test time the guide of a fresh test-task latent starts at the prior and
alone is optimized, with the nets frozen.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Collection, Iterator
from contextlib import contextmanager

import pyro
import torch
from pyro import poutine
from pyro.infer import SVI, Trace_ELBO

from ghp_pyro.buffer import Context, ReplayBuffer, TransitionBatch
from ghp_pyro.likelihoods import TargetRangeError
from ghp_pyro.optim import MultiTensorAdam, TaskRowsAdam
from ghp_pyro.structure import Structure


class NonFiniteLossError(RuntimeError):
    """The ELBO became NaN or infinite."""


class CheckedOnceSVI(SVI):
    """:class:`pyro.infer.SVI` whose steps skip Pyro's argument validation.

    A structure's model is validated once, when its guides are set up at construction (that
    run raises a :class:`~ghp_pyro.structure.StructureError` for a model that does not follow
    the interface); per step the checks of every distribution's arguments cost about 10% of an
    SVI step at the ``cpu`` preset's sizes, and a NaN or infinite loss is still caught by the
    callers (:class:`NonFiniteLossError`).
    """

    def step(self, *args, **kwargs) -> float:
        with pyro.validation_enabled(False):
            return super().step(*args, **kwargs)


def make_elbo(structure: Structure, num_particles: int = 2) -> Trace_ELBO:
    """The paper's loss: ``num_particles`` latent samples, vectorized."""
    return Trace_ELBO(
        num_particles=num_particles,
        vectorize_particles=True,
        max_plate_nesting=structure.max_plate_nesting,
    )


def fit_normalizers(structure: Structure, buffer: ReplayBuffer) -> None:
    """Standardize the nets' inputs and targets with the statistics of all data so far."""
    structure.dynamics.fit_normalizer(
        torch.cat([buffer.obs, buffer.act], -1), buffer.next_obs - buffer.obs
    )
    try:
        structure.reward.fit_normalizer(
            torch.cat([buffer.obs, buffer.act, buffer.next_obs], -1), buffer.reward[:, None]
        )
    except TargetRangeError as e:  # a log-scale reward below its offset: the config's to fix
        raise TargetRangeError(f"model.reward_log_offset: {e}") from e


class Trainer:
    """Trains nets and guide together on all data so far.

    :param structure: the structure to train.
    :param lr: Adam learning rate.
    :param weight_decay: L2 decay on the nets' parameters (not on the guide's), against the
        per-transition loss; see :meth:`svi_for` for its weight against each member's data.
    :param num_particles: latent samples per step (the paper's M = 2).
    :param early_stopping: ``(holdout_fraction, eval_every, patience)``, with ``stop_on``
        (``"nll"``, the default, or ``"mse"``) as a fourth (see
        :class:`~ghp_pyro.config.TrainConfig`), or ``None``: every step on all the data.
    """

    def __init__(
        self,
        structure: Structure,
        lr: float = 1e-3,
        weight_decay: float = 5e-5,
        num_particles: int = 2,
        early_stopping: tuple[float, int, int] | None = None,
    ) -> None:
        self.structure = structure
        self.early_stopping = early_stopping if early_stopping and early_stopping[0] else None
        #: The last :meth:`fit`'s early stop: ``stopped_at`` (steps taken) and ``heldout_nll``
        #: or ``heldout_mse`` (the best look's, whose weights were kept); empty without early
        #: stopping.
        self.last_stop: dict[str, float] = {}
        # The decay is the nets' alone: not the guide's, nor a structure's own prior parameters.
        nets = (structure.dynamics._pyro_name + ".", structure.reward._pyro_name + ".")

        def optim_args(param_name: str) -> dict:
            decay = weight_decay if param_name.startswith(nets) else 0.0
            return {"lr": lr, "weight_decay": decay}

        self._optim_args = optim_args
        self.optim = MultiTensorAdam(optim_args)
        self.elbo = make_elbo(structure, num_particles)

    def restart(self, weights: dict[str, torch.Tensor]) -> None:
        """Start again from ``weights`` (a state dict of the structure) with a fresh
        optimizer."""
        self.structure.load_state_dict(weights)
        self.optim = MultiTensorAdam(self._optim_args)

    def svi_for(self, num_data: int) -> SVI:
        """SVI on the ELBO per transition (the full-data ELBO over ``num_data``).

        The optimum is the same; the scale makes the weight decay a decay against a mean loss,
        whatever the amount of data. In that loss each member's data weigh ``1/E`` (so that the
        data count once against the KL of the latents), while the decay and the log-variance
        bound penalty act on each member's own parameters at full weight: against a member's
        data they weigh ``E`` times what they do in a PETS member's loss (at ``E = 5``, PETS
        would call them a decay of 2.5e-4 and a penalty of 0.05). Dividing both by ``E`` fitted
        held-out transitions worse, not better, on both seeds tried (``docs/RESULTS.md``).
        """
        scale = 1.0 / max(1, num_data)
        return CheckedOnceSVI(poutine.scale(self.structure.model, scale),
                              poutine.scale(self.structure.guide, scale), self.optim,
                              loss=self.elbo)

    def fit(
        self,
        buffer: ReplayBuffer,
        steps: int,
        batch_size: int = 256,
        generator: torch.Generator | None = None,
        callback: Callable[[int, float], None] | None = None,
    ) -> list[float]:
        """Run ``steps`` SVI steps on minibatches of fresh per-member bootstraps of ``buffer``.

        With early stopping, a random part of ``buffer`` (``generator``'s draw) is held out
        and never trained on; its score (NLL or the means' squared error) is looked at every
        ``eval_every`` steps and the fit ends with the best look's weights (nets and guide)
        after ``patience`` looks without an improvement of 1% of its size.

        :returns: the loss (negative ELBO, per transition) of every step taken.
        :raises NonFiniteLossError: naming the step, when the loss is NaN or infinite.
        """
        held_out = None
        if self.early_stopping is not None:
            order = torch.randperm(len(buffer), generator=generator)
            cut = max(1, round(self.early_stopping[0] * len(buffer)))
            held_out, buffer = buffer.rows(order[:cut]), buffer.rows(order[cut:])
        # The data go to the nets' device once a round; minibatches are gathered there.
        data = buffer.to(self.structure.dynamics.input_loc.device)
        fit_normalizers(self.structure, data)
        boot = buffer.bootstrap(self.structure.config.ensemble_size, generator).to(data.device)
        svi = self.svi_for(len(buffer))
        losses = []
        stopper = None if held_out is None else _Patience(self.structure, held_out,
                                                          *self.early_stopping[1:])
        for step, positions in enumerate(_minibatches(len(buffer), batch_size, steps, generator)):
            loss = svi.step(data.batch(boot, positions))
            if not math.isfinite(loss):  # NaN predictions make a NaN loss
                raise NonFiniteLossError(f"training loss is {loss} at SVI step {step}")
            losses.append(loss)
            if callback is not None:
                callback(step, loss)
            if stopper is not None and stopper.stop_after(step + 1):
                break
        if stopper is not None:
            self.last_stop = stopper.finish(len(losses))
        return losses


class _Patience:
    """Early stopping on held-out transitions (mbrl-lib's ``ModelTrainer`` with patience):
    the best look's state kept, restored at the end."""

    def __init__(self, structure: Structure, held_out: ReplayBuffer, every: int,
                 patience: int, stop_on: str = "nll") -> None:
        self.structure, self.held_out = structure, held_out
        self.every, self.patience, self.stop_on = every, patience, stop_on
        self.best, self.best_state, self.bad = math.inf, None, 0

    def score(self) -> float:
        if self.stop_on == "mse":
            return heldout_mse(self.structure, self.held_out)
        return float(member_nll(self.structure, self.held_out).mean())

    def stop_after(self, steps: int) -> bool:
        if steps % self.every:
            return False
        score = self.score()
        if self.best_state is None or self.best - score > 0.01 * abs(self.best):
            self.best, self.bad = score, 0
            self.best_state = {k: v.detach().clone()
                               for k, v in self.structure.state_dict().items()}
        else:
            self.bad += 1
        return self.bad >= self.patience

    def finish(self, steps: int) -> dict[str, float]:
        if self.best_state is not None:
            self.structure.load_state_dict(self.best_state)
        return {"stopped_at": steps, f"heldout_{self.stop_on}": round(self.best, 4)}


def _minibatches(
    n: int, batch_size: int, steps: int, generator: torch.Generator | None
) -> Iterator[torch.Tensor]:
    """Positions of ``steps`` minibatches, shuffled epoch by epoch (or the whole data if small)."""
    if n <= batch_size:
        for _ in range(steps):
            yield torch.arange(n)
        return
    order = torch.randperm(n, generator=generator)
    at = 0
    for _ in range(steps):
        if at + batch_size > n:
            order, at = torch.randperm(n, generator=generator), 0
        yield order[at : at + batch_size]
        at += batch_size


@contextmanager
def frozen_nets(structure: Structure) -> Iterator[None]:
    """The nets take no gradient: weights unchanged, nothing accumulated into ``.grad``."""
    nets = (structure.dynamics, structure.reward)
    before = [[p.requires_grad for p in net.parameters()] for net in nets]
    for net in nets:
        net.requires_grad_(False)
    try:
        with warnings.catch_warnings():
            # Pyro notes that frozen params are not registered: that is the point.
            warnings.filterwarnings("ignore", message=".*requires_grad=False")
            yield
    finally:
        for net, flags in zip(nets, before):
            for p, flag in zip(net.parameters(), flags):
                p.requires_grad_(flag)


class Adapter:
    """Test-time inference of fresh test-task latents, with the nets frozen, for one test task
    or several adapted together.

    Construction resets the test latents to the prior; each :meth:`step` is one adaptation
    round (``iterations`` SVI steps on each task's transitions so far), and the posterior
    carries over between rounds. Test task ``i`` of ``num_tasks`` is context ``i`` of every
    plate (``Context.test(family, i, num_tasks)``), with a guide of its own. The ELBO is a
    sum over the tasks, each term depending on its task's guide alone, and Adam is elementwise
    with a step count per task (:class:`~ghp_pyro.optim.TaskRowsAdam`); a round moves only the
    tasks it has data of, so a task whose episode ended keeps its posterior and optimizer
    state. With the same minibatches and guide draws, each task's posterior follows the path
    it would alone (tests check it). One SVI step serves every task.

    :param structure: a trained structure.
    :param lr: learning rate (the paper uses 5x the training rate).
    :param num_particles: latent samples per step.
    :param num_tasks: test tasks adapted together.
    """

    def __init__(self, structure: Structure, lr: float = 5e-3, num_particles: int = 2,
                 num_tasks: int = 1) -> None:
        self.structure = structure
        structure.reset_test_latents(num_tasks)
        self.contexts = [Context.test(structure.family, i, num_tasks) for i in range(num_tasks)]
        self.context = self.contexts[0]
        # Blocking the nets' param sites keeps them out of the optimizer.
        model = poutine.block(structure.model, hide_types=["param"])
        self.optim = TaskRowsAdam({"lr": lr}, structure.test_guide.task_rows())
        self.svi = CheckedOnceSVI(model, structure.test_guide, self.optim,
                                  loss=make_elbo(structure, num_particles))

    def reset_sites(self, sites: list[str], index: int) -> None:
        """Put test task ``index``'s latents ``sites`` back at their prior, with the optimizer
        of a fresh guide (no moments, no steps), the other tasks' and sites' untouched (a
        detected change of a factor); a site shared by the tasks (a global latent
        ``refit_at_test`` names) starts over whole."""
        self.optim.reset_rows(self.structure.test_guide.reset_rows(sites, index), index)

    def step(
        self,
        buffer: ReplayBuffer,
        iterations: int = 100,
        batch_size: int = 256,
        generator: torch.Generator | None = None,
    ) -> list[float]:
        """One adaptation round on the (first) test task's transitions ``buffer``."""
        return self.step_tasks({0: buffer}, iterations, batch_size,
                               None if generator is None else {0: generator})

    def step_tasks(
        self,
        data: dict[int, ReplayBuffer],
        iterations: int = 100,
        batch_size: int = 256,
        generators: dict[int, torch.Generator] | None = None,
    ) -> list[float]:
        """One adaptation round of the test tasks ``data`` names (index -> its transitions so
        far), all in each SVI step: each task's minibatches are its own (of ``batch_size``
        transitions, or all of them when fewer; from ``generators[i]`` where given), weighed
        by its ``N_t / B_t``.

        :returns: the loss per transition of every step.
        """
        data = {i: b for i, b in data.items() if len(b)}
        if not self.structure.has_latents or not data:
            return []
        device = self.structure.dynamics.input_loc.device
        dtype = self.structure.dynamics.input_loc.dtype  # (float64 nets: tests of exactness)
        gens = generators or {}
        columns: dict[str, list[torch.Tensor]] = {"obs": [], "act": [], "next_obs": [],
                                                  "reward": []}
        schedule, tasks, weights, offset = [], [], [], 0
        for i, buffer in data.items():
            n = len(buffer)
            for key in columns:
                columns[key].append(getattr(buffer, key).to(device=device, dtype=dtype))
            steps = torch.stack(list(_minibatches(n, batch_size, iterations, gens.get(i))))
            schedule.append(steps.to(device) + offset)
            b = steps.shape[1]
            tasks.append(torch.full((b,), i, dtype=torch.long, device=device))
            weights.append(torch.full((b,), n / b, device=device))
            offset += n
        rows = {k: torch.cat(v) for k, v in columns.items()}
        self.optim.active = set(data)  # the others' rows and optimizer state stay as they are
        positions = torch.cat(schedule, dim=1)  # [iterations, sum of B_t]
        members = self.structure.config.ensemble_size
        width = positions.shape[1]
        # Every member sees all of each test task's data: it is the evidence about z.
        context = torch.cat(tasks).expand(members, width)
        num_contexts = dict(self.context.sizes)
        row_weight, everything = torch.cat(weights), torch.arange(width, device=device)
        total = sum(len(b) for b in data.values())
        losses = []
        with frozen_nets(self.structure):
            for step in range(iterations):
                idx = positions[step].expand(members, width)
                batch = TransitionBatch(
                    obs=rows["obs"][idx], act=rows["act"][idx], next_obs=rows["next_obs"][idx],
                    reward=rows["reward"][idx],
                    contexts={name: context for name in num_contexts},
                    num_contexts=num_contexts, num_data=width, positions=everything,
                    row_weight=row_weight)
                loss = self.svi.step(batch) / total
                if not math.isfinite(loss):
                    raise NonFiniteLossError(f"adaptation loss is {loss} at SVI step {step}")
                losses.append(loss)
        return losses

    def latents(self, num_particles: int) -> dict[str, torch.Tensor]:
        """Samples of the adapted (first) test task's latents for the planner."""
        return self.structure.latents(self.context, num_particles)


def _log_likelihood(
    structure: Structure,
    buffer: ReplayBuffer,
    context: Context | None = None,
    latents: dict[str, torch.Tensor] | str = "posterior",
    sites: tuple[str, ...] = ("delta", "reward"),
) -> torch.Tensor:
    """Log-likelihood of every transition of ``buffer`` under each member, ``[E, n]`` (see
    :func:`member_nll`)."""
    trace = transition_trace(structure, buffer, context, latents)
    return sum(trace.nodes[site]["fn"].log_prob(trace.nodes[site]["value"]) for site in sites)


def transition_trace(
    structure: Structure,
    buffer: ReplayBuffer,
    context: Context | None,
    latents: dict[str, torch.Tensor] | str,
) -> poutine.Trace:
    """The model's trace on every transition of ``buffer`` under each member, its latents
    conditioned on ``latents`` (see :func:`member_nll`)."""
    n = len(buffer)
    members = structure.config.ensemble_size
    batch = buffer.to(structure.dynamics.input_loc.device).batch(
        torch.arange(n).expand(members, -1), torch.arange(n), context)
    if latents == "posterior":
        guide = structure.test_guide if context is not None and context.is_test else structure.guide
        values = guide.median(batch)
    elif latents == "prior":
        values = {name: torch.zeros_like(loc) for name, (loc, _) in structure.posterior(
            test=context is not None and context.is_test).items()}
    else:
        values = dict(latents)
    return poutine.trace(poutine.condition(structure.model, data=values)).get_trace(batch)


@torch.no_grad()
def member_nll(
    structure: Structure,
    buffer: ReplayBuffer,
    context: Context | None = None,
    latents: dict[str, torch.Tensor] | str = "posterior",
    sites: tuple[str, ...] = ("delta", "reward"),
) -> torch.Tensor:
    """Negative log-likelihood per transition of ``buffer`` under each member: ``[E]``.

    :param context: put every row in this context (e.g. a test task's, or the training
        contexts of an unseen combination); default: each row's own training contexts.
    :param latents: ``"posterior"`` (the guide's means; the test guide's when
        ``context.is_test``), ``"prior"`` (the prior mean, zeros), or explicit site values.
    :param sites: the observed sites to score: ``("delta",)`` for the dynamics alone,
        ``("reward",)`` for the reward alone; default both, summed.
    """
    return -_log_likelihood(structure, buffer, context, latents, sites).mean(-1)


@torch.no_grad()
def one_step_errors(structure: Structure, buffer: ReplayBuffer) -> dict[str, float | list]:
    """How well each net predicts one step of ``buffer`` (each row in its task's training
    contexts, the latents at the guide's means), averaged over the members and transitions:
    the diagnostics model-based RL looks at first (mbrl-lib's model evaluation).

    :returns: ``dynamics_nll`` (nats per transition, the state change's whole vector),
        ``dynamics_mse`` (per state dimension: each member's predicted mean against the true
        change), ``reward_nll`` and ``reward_mse``.
    """
    trace = transition_trace(structure, buffer, None, "posterior")
    out: dict[str, float | list] = {}
    for site, name in (("delta", "dynamics"), ("reward", "reward")):
        node = trace.nodes[site]
        out[f"{name}_nll"] = float(-node["fn"].log_prob(node["value"]).mean())
        squared = (node["fn"].mean - node["value"]) ** 2  # [E, n, ds] or [E, n]
        mse = squared.mean(dim=(0, 1))
        out[f"{name}_mse"] = mse.tolist() if mse.ndim else float(mse)
    return out


def heldout_mse(structure: Structure, buffer: ReplayBuffer) -> float:
    """The squared error of the nets' predicted means on ``buffer``, averaged over the
    members, transitions and outputs (the state change's dimensions and the reward), the
    latents at the guide's means: what mbrl-lib's ``ModelTrainer`` stops on."""
    errors = one_step_errors(structure, buffer)
    dynamics = errors["dynamics_mse"]
    return (sum(dynamics) + errors["reward_mse"]) / (len(dynamics) + 1)


@torch.no_grad()
def transition_nll(
    structure: Structure,
    buffer: ReplayBuffer,
    context: Context | None = None,
    latents: str | dict[str, torch.Tensor] = "posterior",
    sites: tuple[str, ...] = ("delta", "reward"),
) -> torch.Tensor:
    """Negative log-likelihood of each transition of ``buffer``, averaged over the members:
    ``[n]`` (arguments as for :func:`member_nll`)."""
    return -_log_likelihood(structure, buffer, context, latents, sites).mean(0)


@torch.no_grad()
def log_bayes_factors(structure: Structure, window: ReplayBuffer, context: Context,
                      hypotheses: dict[str, Collection[str]], samples: int,
                      generator: torch.Generator) -> dict[str, float]:
    """Per hypothesis, the log Bayes factor of a window of a test task's transitions: its
    predictive log-likelihood with the hypothesis' latent sites drawn afresh from their prior
    against with every latent from the current test guide.

    Each of ``samples`` latent draws (the same standard normal draws under every hypothesis)
    keeps one member (draw ``s``: member ``s mod E``) along the whole window, as TS-infinity's
    particles do; the predictive likelihood is the mean over the draws of each one's
    likelihood of the window (log-mean-exp).

    :param hypotheses: name -> the latent sites it redraws from the prior (e.g. a factor's).
    :param generator: the draws' stream (the global one is left alone: the agent's).
    """
    guide = structure.test_guide
    members, n = structure.config.ensemble_size, len(window)
    device = structure.dynamics.input_loc.device
    batch = window.to(device).batch(torch.arange(n).expand(members, -1), torch.arange(n),
                                    context)
    nesting = structure.max_plate_nesting
    eps = {}
    for name, (shape, event_dim) in guide.latent_shapes().items():
        lead = (samples,) + (1,) * (nesting - (len(shape) - event_dim))
        eps[name] = torch.randn(lead + tuple(shape), generator=generator).to(device)
    member = torch.arange(samples, device=device) % members

    def log_likelihood(values: dict[str, torch.Tensor]) -> float:
        with pyro.plate("detector_samples", samples, dim=-(nesting + 1)):
            trace = poutine.trace(poutine.condition(structure.model, data=values)
                                  ).get_trace(batch)
        log_p = sum(trace.nodes[site]["fn"].log_prob(trace.nodes[site]["value"])
                    for site in ("delta", "reward")).reshape(samples, members, n)
        per_draw = log_p[torch.arange(samples, device=device), member].sum(-1)
        return float(torch.logsumexp(per_draw, 0) - math.log(samples))

    current = log_likelihood(guide.draws(eps))
    return {h: log_likelihood(guide.draws(eps, sites)) - current
            for h, sites in hypotheses.items()}
