"""Benchmark of the planner's hot path: full CEM / TS-infinity planning steps on learned nets.

Three things are timed in one process, interleaved so that they see the same machine state:

- ours: :class:`~ghp_pyro.planning.CEMPlanner` with :class:`~ghp_pyro.planning.LearnedModel`;
- the straightforward implementation of the same step, the pattern of mbrl-lib's PETS: per
  layer ``x.matmul(W) + b`` then SiLU, inputs concatenated and standardized every step, a
  permutation gather into member groups and a scatter back every step, fresh Gaussian noise
  every step (same CEM loop, same nets);
- the roofline: the hidden layer's batched matmul at the planner's own shapes,
  ``[E, population * P / E, hidden] x [E, hidden, hidden]``.

FLOPs count ``2 * in * out`` per layer per row for every net evaluated (dynamics and reward),
whatever shortcut an implementation takes.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F

from ghp_pyro.nets import GaussianEnsemble
from ghp_pyro.planning import (
    CEMConfig,
    CEMPlanner,
    LearnedModel,
    PlanningModel,
    Rollout,
    RowLayout,
)

REWARD_HIDDEN = (32,)  # the paper's reward net: 1 hidden layer of 32 units


def _net_flop_per_row(net: GaussianEnsemble) -> int:
    sizes = (net.input_dim + net.latent_dim, *net.hidden, 2 * net.output_dim)
    return sum(2 * i * o for i, o in zip(sizes[:-1], sizes[1:]))


def _plain_forward(net: GaussianEnsemble, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``GaussianEnsemble`` evaluated the plain way, on concatenated inputs ``[E, n, in]``."""
    d_in = net.input_dim
    x = torch.cat(((x[..., :d_in] - net.input_loc) / net.input_scale, x[..., d_in:]), -1)
    for layer in net.layers:
        x = F.silu(x.matmul(layer.weight) + layer.bias)
    return net.head_to_gaussian(x.matmul(net.head.weight) + net.head.bias)


class StraightforwardModel(PlanningModel):
    """The same two nets, rolled out the plain (mbrl-lib) way; for benchmarking only."""

    def __init__(self, dynamics_net: GaussianEnsemble, reward_net: GaussianEnsemble) -> None:
        self.dynamics_net, self.reward_net = dynamics_net, reward_net
        self.ensemble_size = dynamics_net.ensemble_size
        self.dynamics_latent_dim = dynamics_net.latent_dim
        self.reward_latent_dim = reward_net.latent_dim

    def start_rollout(
        self,
        layout: RowLayout,
        actions: torch.Tensor,
        z_dynamics: torch.Tensor,
        z_reward: torch.Tensor,
        tasks: torch.Tensor,
        sample_reward: bool,
        generator: torch.Generator | None = None,
    ) -> Rollout:
        return _StraightforwardRollout(self, layout, actions, z_dynamics, z_reward)


class _StraightforwardRollout:
    def __init__(
        self,
        model: StraightforwardModel,
        layout: RowLayout,
        actions: torch.Tensor,
        z_dynamics: torch.Tensor,
        z_reward: torch.Tensor,
    ) -> None:
        self.model, self.layout = model, layout
        self.e = layout.members
        self.actions = layout.actions(actions)  # [H, M, C, da]
        rows = layout.members * layout.rows
        # TS-infinity as mbrl-lib does it: a random assignment of flat rows to members, fixed
        # for the rollout, applied by a gather before and a scatter after every model call.
        self.perm = torch.randperm(rows, device=actions.device)

        def flat_rows(z: torch.Tensor) -> torch.Tensor:
            return layout.row_latents(layout.slot_latents(z)).reshape(rows, -1)

        self.z_dynamics, self.z_reward = flat_rows(z_dynamics), flat_rows(z_reward)

    def _call(self, net: GaussianEnsemble, x: torch.Tensor, sample: bool) -> torch.Tensor:
        grouped = x[self.perm].view(self.e, -1, x.shape[-1])
        mean, logvar = _plain_forward(net, grouped)
        if sample:
            mean = mean + torch.randn_like(mean) * torch.exp(0.5 * logvar)
        out = torch.empty_like(mean.reshape(-1, mean.shape[-1]))
        out[self.perm] = mean.reshape(-1, mean.shape[-1])
        return out

    def step(self, t: int, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        m, c, da = self.actions.shape[1:]
        k = self.layout.per_member
        flat_obs = obs.reshape(-1, obs.shape[-1])
        act = self.actions[t][:, :, None].expand(m, c, k, da).reshape(flat_obs.shape[0], -1)
        delta = self._call(
            self.model.dynamics_net, torch.cat((flat_obs, act, self.z_dynamics), -1), True
        )
        next_obs = flat_obs + delta
        reward = self._call(
            self.model.reward_net,
            torch.cat((flat_obs, act, next_obs, self.z_reward), -1),
            False,
        )
        return next_obs.view_as(obs), reward.view(obs.shape[:2])


def _random_nets(
    obs_dim: int,
    act_dim: int,
    latent_dim: int,
    hidden: int,
    layers: int,
    ensemble: int,
    device: torch.device,
) -> tuple[GaussianEnsemble, GaussianEnsemble]:
    dynamics = GaussianEnsemble(
        (obs_dim, act_dim), latent_dim, obs_dim, (hidden,) * layers, ensemble
    )
    reward = GaussianEnsemble((obs_dim, act_dim, obs_dim), latent_dim, 1, REWARD_HIDDEN, ensemble)
    with torch.no_grad():
        # Small predicted deltas keep random trajectories bounded over the horizon, like a
        # trained model's: diverging states would make the timings about denormals and NaNs.
        dynamics.target_scale.fill_(0.05)
        dynamics.max_logvar.fill_(-2.0)
    return dynamics.to(device), reward.to(device)


def _timed(fn: Callable[[], Any], device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - start


def bench_planner(
    obs_dim: int = 4,
    act_dim: int = 1,
    latent_dim: int = 4,
    hidden: int = 200,
    layers: int = 4,
    ensemble: int = 5,
    population: int = 350,
    particles: int = 20,
    horizon: int = 15,
    iterations: int = 5,
    device: str | torch.device = "cpu",
    repeats: int = 3,
    roofline_repeats: int = 20,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Time full planning steps, the straightforward step and the roofline matmul.

    The dynamics net has ``layers`` hidden layers of ``hidden`` units, the reward net one of
    32; both take a latent of ``latent_dim`` (fresh per CEM iteration). Each of ``repeats``
    rounds times one planning step of ours, one of the straightforward implementation and
    ``roofline_repeats`` roofline matmuls, after one warm-up round; medians are reported.

    :return: sizes, ``seconds_per_step``, ``model_steps_per_s`` (population x particles x
        horizon x iterations per second), ``gflop_per_s``, ``straightforward_seconds_per_step``,
        ``straightforward_gflop_per_s``, ``speedup`` (straightforward time / ours),
        ``roofline_gflop_per_s``, ``roofline_fraction`` (ours / roofline GFLOP/s), and the
        machine (torch version, threads, load average).
    """
    say = progress or (lambda message: None)
    device = torch.device(device)
    torch.manual_seed(seed)
    dynamics, reward = _random_nets(obs_dim, act_dim, latent_dim, hidden, layers, ensemble, device)
    config = CEMConfig(
        horizon=horizon, population=population, iterations=iterations, particles=particles
    )
    low, high = [-1.0] * act_dim, [1.0] * act_dim
    ours = CEMPlanner(LearnedModel(dynamics, reward), low, high, config, device=device)
    plain = CEMPlanner(StraightforwardModel(dynamics, reward), low, high, config, device=device)
    obs = torch.randn(obs_dim, device=device)
    n_latents = ours.num_latent_samples

    def latents() -> dict[str, torch.Tensor]:
        return {
            key: torch.randn(n_latents, latent_dim, device=device) for key in ("dynamics", "reward")
        }

    rows = population * particles // ensemble
    x = torch.randn(ensemble, rows, hidden, device=device)
    w = torch.randn(ensemble, hidden, hidden, device=device) / hidden**0.5
    out = torch.empty(ensemble, rows, hidden, device=device)

    def roofline() -> None:
        with torch.inference_mode():
            for _ in range(roofline_repeats):
                torch.bmm(x, w, out=out)

    times: dict[str, list[float]] = {"ours": [], "plain": [], "roofline": []}
    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    for round_ in range(repeats + 1):  # round 0 warms up
        say(f"round {round_}/{repeats}{' (warm-up)' if round_ == 0 else ''}")
        z = latents()
        t_ours = _timed(lambda z=z: ours.plan(obs, z), device)
        t_plain = _timed(lambda z=z: plain.plan(obs, z), device)
        t_roof = _timed(roofline, device) / roofline_repeats
        if round_:
            times["ours"].append(t_ours)
            times["plain"].append(t_plain)
            times["roofline"].append(t_roof)
    load_after = os.getloadavg()[0] if hasattr(os, "getloadavg") else None

    model_steps = population * particles * horizon * iterations
    flop_per_model_step = _net_flop_per_row(dynamics) + _net_flop_per_row(reward)
    flop_per_step = model_steps * flop_per_model_step
    seconds = statistics.median(times["ours"])
    plain_seconds = statistics.median(times["plain"])
    roof_seconds = statistics.median(times["roofline"])
    gflops = flop_per_step / seconds / 1e9
    roof_gflops = 2 * ensemble * rows * hidden * hidden / roof_seconds / 1e9
    return {
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "latent_dim": latent_dim,
        "hidden": hidden,
        "layers": layers,
        "ensemble": ensemble,
        "population": population,
        "particles": particles,
        "horizon": horizon,
        "iterations": iterations,
        "device": str(device),
        "repeats": repeats,
        "seconds_per_step": seconds,
        "seconds_per_step_all": times["ours"],
        "model_steps_per_s": model_steps / seconds,
        "flop_per_step": flop_per_step,
        "gflop_per_s": gflops,
        "straightforward_seconds_per_step": plain_seconds,
        "straightforward_seconds_per_step_all": times["plain"],
        "straightforward_gflop_per_s": flop_per_step / plain_seconds / 1e9,
        "speedup": plain_seconds / seconds,
        "roofline_shape": [ensemble, rows, hidden, hidden],
        "roofline_gflop_per_s": roof_gflops,
        "roofline_fraction": gflops / roof_gflops,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "load_average_before": load_before,
        "load_average_after": load_after,
    }
