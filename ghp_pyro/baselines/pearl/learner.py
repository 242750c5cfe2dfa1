"""PEARL's learner: SAC in its first form plus the context encoder, updated together on a
meta-batch of tasks in one batched tensor computation (Rakelly et al., ICML 2019; reference
code: katerakelly/oyster).

- SAC (Haarnoja et al. 2018): twin Q nets, a state-value net V with a Polyak-averaged target
  copy (``tau``), a tanh-Gaussian policy, no learned temperature: the entropy trade-off is set
  by the reward scale.
- The encoder is trained through the critic's Bellman loss plus
  ``kl_weight * KL(q(z | c) || N(0, I))`` (summed over tasks and latent dimensions); the policy
  and V see ``z`` detached. One ``z`` is drawn per task and per gradient step.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ghp_pyro.baselines.pearl.buffers import TaskBuffers, context_of
from ghp_pyro.baselines.pearl.config import PearlConfig
from ghp_pyro.baselines.pearl.nets import (
    ContextEncoder,
    TanhGaussianPolicy,
    kl_to_standard_normal,
    mlp,
)
from ghp_pyro.checkpoint import CheckpointError


class PearlLearner:
    """The nets, their optimizers and the SAC + encoder update, batched over tasks.

    :param cfg: the run's configuration.
    :param obs_dim: observation size.
    :param act_dim: action size (actions in [-1, 1]).
    """

    def __init__(self, cfg: PearlConfig, obs_dim: int, act_dim: int) -> None:
        self.cfg, self.obs_dim, self.act_dim = cfg, obs_dim, act_dim
        L, h = cfg.latent_dim, cfg.hidden
        self.context_dim = obs_dim + act_dim + 1 + (obs_dim if cfg.use_next_obs_in_context else 0)
        # The nets draw their initial weights from one seeded stream, in this order.
        self.encoder = ContextEncoder(self.context_dim, L, cfg.encoder_hidden)
        self.policy = TanhGaussianPolicy(obs_dim + L, act_dim, h)
        self.q1 = mlp([obs_dim + act_dim + L, *h, 1])
        self.q2 = mlp([obs_dim + act_dim + L, *h, 1])
        self.v = mlp([obs_dim + L, *h, 1])
        self.target_v = mlp([obs_dim + L, *h, 1])
        self.target_v.load_state_dict(self.v.state_dict())
        self.target_v.requires_grad_(False)
        self._target_params = list(self.target_v.parameters())
        self._v_params = list(self.v.parameters())
        self.device = torch.device(cfg.device)
        for net in self.nets.values():
            net.to(self.device)
        # Adam is per parameter: one optimizer per backward pass is the same as one per net.
        critic = [*self.encoder.parameters(), *self.q1.parameters(), *self.q2.parameters()]
        actor = [*self.v.parameters(), *self.policy.parameters()]
        fused = self.device.type in ("cpu", "cuda")
        self.optimizers = {
            "critic": torch.optim.Adam(critic, lr=cfg.lr, fused=fused),
            "actor": torch.optim.Adam(actor, lr=cfg.lr, fused=fused),
        }

    @property
    def nets(self) -> dict[str, nn.Module]:
        """Every net by name: ``encoder``, ``policy``, ``q1``, ``q2``, ``v``, ``target_v``."""
        return {"encoder": self.encoder, "policy": self.policy, "q1": self.q1, "q2": self.q2,
                "v": self.v, "target_v": self.target_v}

    # Inference and acting -------------------------------------------------------------------
    def prior(self) -> tuple[Tensor, Tensor]:
        """``(loc, var)`` of ``N(0, I)``, ``[latent_dim]`` each."""
        L = self.cfg.latent_dim
        return torch.zeros(L, device=self.device), torch.ones(L, device=self.device)

    @torch.no_grad()
    def posterior(self, context: Tensor) -> tuple[Tensor, Tensor]:
        """``(loc, var)`` of ``q(z | c)`` for one task's context ``[N, context_dim]``."""
        if len(context) == 0:
            return self.prior()
        loc, var = self.encoder(context.to(self.device)[None])
        return loc[0], var[0]

    @staticmethod
    def sample_z(loc: Tensor, var: Tensor) -> Tensor:
        """One draw of ``z ~ N(loc, var)``."""
        return loc + var.sqrt() * torch.randn_like(loc)

    @torch.no_grad()
    def act(self, obs: np.ndarray, z: Tensor, deterministic: bool = False) -> np.ndarray:
        """An action for one observation under latent ``z``."""
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device).reshape(1, -1)
        mean, log_std = self.policy(torch.cat([o, z.reshape(1, -1)], -1))
        u = mean if deterministic else mean + log_std.exp() * torch.randn_like(mean)
        return torch.tanh(u)[0].cpu().numpy()

    # Training ------------------------------------------------------------------------------
    def update(self, batch: dict[str, Tensor], context: Tensor) -> dict[str, Tensor]:
        """One gradient step on a meta-batch.

        :param batch: RL transitions ``[M, B, ...]`` (keys of :attr:`TaskBuffers.FIELDS`).
        :param context: context transitions ``[M, N, context_dim]`` of the same ``M`` tasks.
        :returns: detached losses: ``q_loss``, ``v_loss``, ``policy_loss``, ``kl``.
        """
        cfg = self.cfg
        M, B = batch["reward"].shape
        obs = batch["obs"].reshape(M * B, -1)
        act = batch["act"].reshape(M * B, -1)
        next_obs = batch["next_obs"].reshape(M * B, -1)
        reward = batch["reward"].reshape(M * B, 1)
        terminal = batch["terminal"].reshape(M * B, 1)

        loc, var = self.encoder(context)
        z_task = self.sample_z(loc, var)
        z = z_task[:, None, :].expand(M, B, cfg.latent_dim).reshape(M * B, -1)
        kl = kl_to_standard_normal(loc, var).sum()

        # Critic and encoder: the Bellman error of both Q nets, plus the KL.
        with torch.no_grad():
            target_v = self.target_v(torch.cat([next_obs, z], -1))
            q_target = cfg.reward_scale * reward + (1.0 - terminal) * cfg.discount * target_v
        sa_z = torch.cat([obs, act, z], -1)
        q_loss = (F.mse_loss(self.q1(sa_z), q_target) + F.mse_loss(self.q2(sa_z), q_target))
        self.optimizers["critic"].zero_grad(set_to_none=True)
        (q_loss + cfg.kl_weight * kl).backward()
        self.optimizers["critic"].step()

        # Policy and V see z detached, and the updated Q nets; their parameters are disjoint,
        # so one backward pass serves both losses.
        zd = z.detach()
        s_z = torch.cat([obs, zd], -1)
        new_act, log_pi, mean, log_std = self.policy.sample(s_z)
        self.q1.requires_grad_(False)  # the policy's loss must not train the Q nets
        self.q2.requires_grad_(False)
        try:
            new_sa_z = torch.cat([obs, new_act, zd], -1)
            min_q = torch.min(self.q1(new_sa_z), self.q2(new_sa_z))
        finally:
            self.q1.requires_grad_(True)
            self.q2.requires_grad_(True)
        v_loss = F.mse_loss(self.v(s_z), (min_q - log_pi).detach())
        policy_loss = ((log_pi - min_q).mean() + cfg.policy_mean_reg * (mean**2).mean()
                       + cfg.policy_std_reg * (log_std**2).mean())
        self.optimizers["actor"].zero_grad(set_to_none=True)
        (v_loss + policy_loss).backward()
        self.optimizers["actor"].step()
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._v_params, cfg.tau)
        return {"q_loss": q_loss.detach(), "v_loss": v_loss.detach(),
                "policy_loss": policy_loss.detach(), "kl": kl.detach()}

    def train(self, replay: TaskBuffers, context: TaskBuffers, steps: int) -> dict[str, float]:
        """``steps`` gradient steps on meta-batches drawn from the buffers; mean losses.

        Draws from torch's global generator (seed it first for a reproducible round).

        :raises NonFiniteLossError: when a mean loss is not finite.
        """
        cfg = self.cfg
        sums: dict[str, Tensor] = {}
        for _ in range(steps):
            tasks = torch.randint(replay.num_tasks, (cfg.meta_batch,))
            batch = replay.sample(tasks, cfg.batch_size)
            ctx = context_of(context.sample(tasks, cfg.context_batch),
                             cfg.use_next_obs_in_context)
            for k, v in self.update(batch, ctx).items():
                sums[k] = sums.get(k, 0.0) + v
        # One device-to-host copy per loss and round, not per step.
        out = {k: float(v) / steps for k, v in sums.items()}
        bad = [k for k, v in out.items() if not math.isfinite(v)]
        if bad:
            from ghp_pyro.inference import NonFiniteLossError

            raise NonFiniteLossError(f"PEARL {', '.join(bad)} became non-finite")
        return out

    def state_dict(self) -> dict[str, Any]:
        """The nets' and optimizers' state dicts."""
        return {"nets": {k: v.state_dict() for k, v in self.nets.items()},
                "optimizers": {k: v.state_dict() for k, v in self.optimizers.items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict`; :class:`CheckpointError` when the sizes differ."""
        try:
            for k, net in self.nets.items():
                net.load_state_dict(state["nets"][k])
            for k, opt in self.optimizers.items():
                opt.load_state_dict(state["optimizers"][k])
        except (KeyError, RuntimeError, ValueError) as e:
            raise CheckpointError(f"the checkpoint's nets do not match the config: "
                                  f"{str(e).splitlines()[0]}") from e
