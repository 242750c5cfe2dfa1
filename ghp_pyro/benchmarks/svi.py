"""Benchmark: one SVI step of the structured model against a hand-written torch step.

Both compute the same 2-sample ELBO (Perez et al. 2020, Eq. loss-plated) on the same data with
the same batched nets (the torch side uses a copy of them and a single ``torch.optim.Adam`` with
the same fused kernel as the Trainer's :class:`~ghp_pyro.optim.MultiTensorAdam`, and skips the
distributions' argument checks as the Trainer's SVI does), timed in one process, interleaved
step by step, so machine noise hits both alike: the ratio is the cost of Pyro's machinery.
"""

from __future__ import annotations

import copy
import dataclasses
import statistics
import time

import pyro
import torch
from torch.distributions import Normal

from ghp_pyro.buffer import ReplayBuffer, TransitionBatch
from ghp_pyro.config import preset
from ghp_pyro.envs.families import get_family
from ghp_pyro.inference import Trainer
from ghp_pyro.models import Structured


class HandWrittenELBO:
    """The structured model's negative ELBO in plain torch, with its own copy of the nets."""

    def __init__(self, structure: Structured, lr: float = 1e-3, weight_decay: float = 0.0,
                 num_particles: int = 2) -> None:
        self.family = structure.family
        self.num_particles = num_particles
        self.dynamics = copy.deepcopy(structure.dynamics)
        self.reward = copy.deepcopy(structure.reward)
        self.locs, self.log_scales = {}, {}
        for site, (loc, scale) in structure.posterior().items():
            self.locs[site] = loc.clone().requires_grad_()
            self.log_scales[site] = scale.log().requires_grad_()
        nets = [*self.dynamics.parameters(), *self.reward.parameters()]
        guide = [*self.locs.values(), *self.log_scales.values()]
        # The decay on the nets alone, as the Trainer's (L2 added to the gradient, as Adam's
        # weight_decay does); one fused Adam for everything.
        self.optim = torch.optim.Adam([{"params": nets, "weight_decay": weight_decay},
                                       {"params": guide, "weight_decay": 0.0}], lr=lr,
                                      fused=True)

    def loss(self, batch: TransitionBatch) -> torch.Tensor:
        p = self.num_particles
        log_p_minus_q = 0.0
        rows = {}
        for factor in self.family.factors:
            site = f"z_{factor.name}"
            loc, scale = self.locs[site], self.log_scales[site].exp()
            z = loc + scale * torch.randn(p, *loc.shape)
            log_p_minus_q = log_p_minus_q + (
                Normal(0.0, 1.0, validate_args=False).log_prob(z)
                - Normal(loc, scale, validate_args=False).log_prob(z)
            ).sum((-2, -1))
            rows[factor.name] = z[:, batch.contexts[factor.name]]  # [P, E, B, d]
        z_dyn = torch.cat([rows[f.name] for f in self.family.factors_affecting("dynamics")], -1)
        z_rew = torch.cat([rows[f.name] for f in self.family.factors_affecting("reward")], -1)
        scale = batch.num_data / (batch.positions.numel() * batch.ensemble_size)
        mean, logvar = self.dynamics((batch.obs, batch.act), z_dyn)
        log_lik = Normal(mean, (0.5 * logvar).exp(), validate_args=False).log_prob(
            batch.next_obs - batch.obs).sum(-1)
        r_mean, r_logvar = self.reward((batch.obs, batch.act, batch.next_obs), z_rew)
        log_lik = log_lik + Normal(r_mean.squeeze(-1), (0.5 * r_logvar.squeeze(-1)).exp(),
                                   validate_args=False).log_prob(batch.reward)
        elbo = scale * log_lik.sum((-2, -1)) + log_p_minus_q
        penalty = batch.num_data * (self.dynamics.logvar_bound_penalty()
                                    + self.reward.logvar_bound_penalty())
        return (-elbo.mean() + penalty) / batch.num_data  # per transition, as Trainer's

    def step(self, batch: TransitionBatch) -> float:
        self.optim.zero_grad(set_to_none=True)
        loss = self.loss(batch)
        loss.backward()
        self.optim.step()
        return loss.item()


def bench_svi(
    env: str = "crippled-leg-direction-ant",
    hidden: tuple[int, ...] = (256, 256, 256),
    ensemble: int = 5,
    batch_size: int = 256,
    num_data: int = 20_000,
    repeats: int = 30,
    warmup: int = 5,
    seed: int = 0,
) -> dict:
    """Time ``repeats`` interleaved steps of both; medians in milliseconds.

    ``ratio`` is the ratio of the two medians, ``pair_ratio`` the median of the ratios of the
    steps run back to back (the steadier of the two on a machine whose speed drifts).
    """
    torch.manual_seed(seed)
    pyro.clear_param_store()
    family = get_family(env)
    tasks = family.splits()["train"]
    probe = family.make_env(tasks[0])
    obs_dim, act_dim = probe.observation_space.shape[0], probe.action_space.shape[0]
    probe.close()
    buffer = ReplayBuffer(family, tasks)
    per_task = num_data // len(tasks)
    for t in tasks:
        buffer.add(t, torch.randn(per_task, obs_dim), torch.rand(per_task, act_dim) * 2 - 1,
                   torch.randn(per_task, obs_dim), torch.randn(per_task))
    # The family's cpu-preset model (its reward net, e.g. the cartpole's 2x64 with one
    # variance), with the dynamics net of the given sizes; the preset's training settings.
    cfg = preset(env, "cpu")
    model = dataclasses.replace(cfg.model, ensemble_size=ensemble, dynamics_hidden=tuple(hidden))
    structure = Structured(family, tasks, obs_dim, act_dim, model)
    trainer = Trainer(structure, cfg.train.lr, cfg.train.weight_decay, cfg.train.num_particles)
    svi = trainer.svi_for(len(buffer))
    hand = HandWrittenELBO(structure, cfg.train.lr, cfg.train.weight_decay,
                           cfg.train.num_particles)
    boot = buffer.bootstrap(ensemble)
    batches = [buffer.batch(boot, torch.randint(0, len(buffer), (batch_size,)))
               for _ in range(8)]
    pyro_ms, torch_ms = [], []
    for i in range(warmup + repeats):
        batch = batches[i % len(batches)]
        # Each pair runs back to back, in alternating order, so that the machine's slow drifts
        # (2x within minutes on shared cores) hit both steps of a pair alike.
        first, second = (svi.step, hand.step) if i % 2 == 0 else (hand.step, svi.step)
        t0 = time.perf_counter()
        first(batch)
        t1 = time.perf_counter()
        second(batch)
        t2 = time.perf_counter()
        if i >= warmup:
            a, b = 1e3 * (t1 - t0), 1e3 * (t2 - t1)
            pyro_ms.append(a if i % 2 == 0 else b)
            torch_ms.append(b if i % 2 == 0 else a)
    pyro_med, torch_med = statistics.median(pyro_ms), statistics.median(torch_ms)
    pair_ratio = statistics.median(p / t for p, t in zip(pyro_ms, torch_ms))
    return {
        "env": env, "hidden": list(hidden), "reward_hidden": list(model.reward_hidden),
        "heteroscedastic_reward": model.heteroscedastic_reward,
        "ensemble": ensemble, "batch_size": batch_size,
        "num_particles": 2, "repeats": repeats, "threads": torch.get_num_threads(),
        "torch_version": torch.__version__, "pyro_version": pyro.__version__,
        "pyro_ms": round(pyro_med, 3), "torch_ms": round(torch_med, 3),
        "ratio": round(pyro_med / torch_med, 3),
        "pair_ratio": round(pair_ratio, 3),
    }
