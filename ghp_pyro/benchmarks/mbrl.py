"""Side-by-side benchmark, in one process, of our CEM / TS-infinity planner against mbrl-lib's.

What is compared
    One full planning step (all CEM iterations, one action out) of

    - ours: :class:`~ghp_pyro.planning.CEMPlanner` on a
      :class:`~ghp_pyro.planning.LearnedModel`;
    - mbrl-lib 0.2.0's PETS agent, built by its own factories as ``mbrl.algorithms.pets``
      builds it: ``mbrl.util.common.create_one_dim_tr_model`` (a ``GaussianMLP`` ensemble
      in a ``OneDTransitionRewardModel``), a ``ModelEnv`` with the cartpole reward and
      termination functions of ``mbrl.env``, and
      ``mbrl.planning.create_trajectory_optim_agent_for_model`` (a
      ``TrajectoryOptimizerAgent`` over a ``CEMOptimizer``); ``agent.act(obs)`` is timed.

    Weights are random (planning time does not depend on training); mbrl's elite members are
    copied into our dynamics net and both get the same input normalizer, so both roll out the
    same function from the same observation. Timed steps alternate (ours, theirs, ours, ...)
    after one warm-up step of each, so both see the same machine state; medians are reported.

Sizes (mbrl's ``examples/conf``: ``overrides/pets_cartpole.yaml``, ``algorithm/pets.yaml``,
``dynamics_model/gaussian_mlp_ensemble.yaml``; ``action_optimizer/cem.yaml`` is not in the
0.2.0 wheel, so its repository content is written out in :data:`CEM_CFG`)
    cartpole_continuous: obs 4, act 1 in [-1, 1]; dynamics 4 hidden layers of 200, SiLU,
    ensemble of 7 of which the 5 elites plan (``num_elites: 5``); population 350, elite ratio
    0.1, 5 iterations, alpha 0.1, horizon 15, 20 particles, truncated-normal sampling,
    ``return_mean_elites: true``; rewards not learned (``reward_fns.cartpole``), input
    normalizer in float64 (``normalize_double_precision: true``). Their config propagates
    by ``random_model`` (TS-1); this benchmark sets ``fixed_model`` (TS-infinity, as ours).

Our side
    The same sizes with an ensemble of 5 (the members mbrl evaluates) and latent dimension 0:
    mbrl's model has no task latent, so ours runs as the GHP-MDP "generalist". We always learn
    the reward, so ours also evaluates a reward net (1 hidden layer of 32) at every model step:
    extra work that mbrl does not do. CEM settings match PETS': truncated sampling, smoothing
    of the variance, the same termination function (mbrl's).

Install (mbrl-lib must be importable in the same environment as ghp_pyro)::

    python3 -m venv /work/mbrl-venv
    /work/mbrl-venv/bin/pip install torch==2.13.0   # a CPU build; pin it
    /work/mbrl-venv/bin/pip install --no-deps mbrl==0.2.0
    /work/mbrl-venv/bin/pip install omegaconf hydra-core termcolor
    /work/mbrl-venv/bin/pip install -e /work/main

Run: ``/work/mbrl-venv/bin/ghp-pyro bench mbrl [--repeats N] [--threads N] [--json]``.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ghp_pyro.machine import cpu_model
from ghp_pyro.nets import GaussianEnsemble
from ghp_pyro.planning import CEMConfig, CEMPlanner, LearnedModel

INSTALL = (
    "pip install torch==2.13.0 && pip install --no-deps mbrl==0.2.0 && "
    "pip install omegaconf hydra-core termcolor && pip install -e ."
)
REWARD_HIDDEN = (32,)  # our reward net: 1 hidden layer of 32 units
#: mbrl's PETS cartpole values (``pets.yaml``, ``pets_cartpole.yaml``): its trajectory sampling
#: splits the particles evenly over the members that plan (at most the elites)
MBRL_PARTICLES, MBRL_ELITES = 20, 5


def check_mbrl_ensemble_size(size: int | None) -> None:
    """Raise ``ValueError`` (one line) for an ensemble whose planning members do not divide
    mbrl's particles, which mbrl would only find at its first planning step."""
    if size is None:
        return
    planning = min(size, MBRL_ELITES)
    if MBRL_PARTICLES % planning:
        valid = [n for n in range(1, MBRL_ELITES) if MBRL_PARTICLES % n == 0]
        raise ValueError(
            f"invalid --mbrl-ensemble-size {size}: mbrl-lib splits its {MBRL_PARTICLES} "
            f"particles evenly over the {planning} members that plan; valid: "
            f"{', '.join(map(str, valid))} or any size from {MBRL_ELITES} up (its "
            f"{MBRL_ELITES} elites plan)")
#: mbrl-lib's ``examples/conf/action_optimizer/cem.yaml`` (missing from the 0.2.0 wheel).
CEM_CFG: dict[str, Any] = {
    "_target_": "mbrl.planning.CEMOptimizer",
    "num_iterations": "${overrides.cem_num_iters}",
    "elite_ratio": "${overrides.cem_elite_ratio}",
    "population_size": "${overrides.cem_population_size}",
    "alpha": "${overrides.cem_alpha}",
    "lower_bound": "???",
    "upper_bound": "???",
    "return_mean_elites": True,
    "device": "${device}",
    "clipped_normal": "${overrides.cem_clipped_normal}",
}


def _load_avg() -> float | None:
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else None


def _mbrl_cfg(propagation: str, ensemble_size: int | None) -> Any:
    """mbrl's PETS cartpole configuration, read from the installed package's example files
    (``ensemble_size`` overrides their 7 members; elites stay at most their 5)."""
    import mbrl
    import omegaconf

    conf = Path(mbrl.__file__).parent / "examples" / "conf"
    load = omegaconf.OmegaConf.load
    cfg = omegaconf.OmegaConf.create(
        {
            "device": "cpu",  # their default is cuda:0; this compares on the CPU
            "seed": 0,
            "debug_mode": False,
            "algorithm": load(conf / "algorithm" / "pets.yaml"),
            "dynamics_model": load(conf / "dynamics_model" / "gaussian_mlp_ensemble.yaml"),
            "overrides": load(conf / "overrides" / "pets_cartpole.yaml"),
            "action_optimizer": CEM_CFG,
        }
    )
    cfg.dynamics_model.propagation_method = propagation
    if ensemble_size is not None:
        cfg.dynamics_model.ensemble_size = ensemble_size
        cfg.overrides.num_elites = min(cfg.overrides.num_elites, ensemble_size)
    # Hydra >= 1.1 instantiates nested _target_ nodes; mbrl 0.2.0 (written for hydra 1.0)
    # expects them passed on as configs (the activation, the optimizer).
    cfg.dynamics_model._recursive_ = False
    cfg.algorithm.agent._recursive_ = False
    return cfg


def _build_mbrl(
    propagation: str, ensemble_size: int | None, data: tuple[np.ndarray, np.ndarray], seed: int
) -> tuple[Any, Any, Any]:
    """mbrl's agent, built as ``mbrl.algorithms.pets.train`` builds it; returns ``(agent,
    dynamics model wrapper, cfg)``."""
    import mbrl.env.cartpole_continuous as cartpole_env
    import mbrl.env.reward_fns as reward_fns
    import mbrl.env.termination_fns as termination_fns
    import mbrl.models
    import mbrl.planning
    import mbrl.types
    import mbrl.util.common

    cfg = _mbrl_cfg(propagation, ensemble_size)
    env = cartpole_env.CartPoleEnv()
    obs_shape, act_shape = env.observation_space.shape, env.action_space.shape
    torch.manual_seed(seed)
    model = mbrl.util.common.create_one_dim_tr_model(cfg, obs_shape, act_shape)
    obs, act = data
    # A normalizer fitted to data, as their training loop leaves it (float64 statistics).
    model.update_normalizer(mbrl.types.TransitionBatch(obs, act, obs, None, None, None))
    members = model.model.num_members
    if model.num_elites and model.num_elites < members:
        # Their ModelTrainer keeps the num_elites best members after each fit.
        model.set_elite(list(range(model.num_elites)))
    generator = torch.Generator(device=cfg.device)
    generator.manual_seed(seed)
    model_env = mbrl.models.ModelEnv(
        env, model, termination_fns.cartpole, reward_fns.cartpole, generator=generator
    )
    agent = mbrl.planning.create_trajectory_optim_agent_for_model(
        model_env, cfg.algorithm.agent, num_particles=cfg.algorithm.num_particles
    )
    return agent, model, cfg


def _build_ours(mbrl_model: Any, cfg: Any) -> tuple[CEMPlanner, GaussianEnsemble]:
    """Our planner at mbrl's sizes, its dynamics net a copy of mbrl's elite members."""
    import mbrl.env.termination_fns as termination_fns

    gmlp = mbrl_model.model
    obs_dim, act_dim = gmlp.out_size, gmlp.in_size - gmlp.out_size
    elites = gmlp.elite_models or list(range(gmlp.num_members))
    e = len(elites)
    hidden = (gmlp.hidden_layers[0][0].out_size,) * len(gmlp.hidden_layers)
    dynamics = GaussianEnsemble((obs_dim, act_dim), 0, obs_dim, hidden, e)
    reward = GaussianEnsemble((obs_dim, act_dim, obs_dim), 0, 1, REWARD_HIDDEN, e)
    theirs = [layer[0] for layer in gmlp.hidden_layers] + [gmlp.mean_and_logvar]
    with torch.no_grad():
        for mine, their in zip([*dynamics.layers, dynamics.head], theirs):
            mine.weight.copy_(their.weight[elites])
            mine.bias.copy_(their.bias[elites])
        dynamics.min_logvar.copy_(gmlp.min_logvar.expand_as(dynamics.min_logvar))
        dynamics.max_logvar.copy_(gmlp.max_logvar.expand_as(dynamics.max_logvar))
        norm = mbrl_model.input_normalizer
        dynamics.input_loc.copy_(norm.mean[0].float())
        dynamics.input_scale.copy_(norm.std[0].float())
    over = cfg.overrides
    config = CEMConfig(
        horizon=over.planning_horizon,
        population=over.cem_population_size,
        elite_fraction=over.cem_elite_ratio,
        iterations=over.cem_num_iters,
        alpha=over.cem_alpha,
        smoothing="variance",  # PETS' (and mbrl's) rule
        particles=cfg.algorithm.num_particles,
        sampling="clip" if over.cem_clipped_normal else "truncated",
    )

    def termination(next_obs: torch.Tensor) -> torch.Tensor:
        # mbrl's own cartpole termination, on our [M, R, ds] rows.
        flat = next_obs.reshape(-1, next_obs.shape[-1])
        return termination_fns.cartpole(None, flat).view(next_obs.shape[:-1])

    low, high = [-1.0] * act_dim, [1.0] * act_dim  # cartpole_continuous' action space
    planner = CEMPlanner(LearnedModel(dynamics, reward), low, high, config, termination)
    return planner, dynamics


def _same_function(mbrl_model: Any, dynamics: GaussianEnsemble, x: np.ndarray) -> float:
    """Largest difference of the two dynamics nets' means on ``x`` (a check of the copy)."""
    gmlp = mbrl_model.model
    obs_dim = gmlp.out_size
    with torch.no_grad():
        their_in = mbrl_model._get_model_input(x[:, :obs_dim], x[:, obs_dim:])
        their_mean, _ = gmlp(their_in[None].expand(gmlp.num_members, -1, -1), use_propagation=False)
        elites = gmlp.elite_models or list(range(gmlp.num_members))
        t = torch.as_tensor(x, dtype=torch.float32)
        our_mean, _ = dynamics((t[:, :obs_dim], t[:, obs_dim:]))
    return float((their_mean[elites] - our_mean).abs().max())


def _timed(fn: Callable[[], Any]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def bench_mbrl(
    repeats: int = 3,
    threads: int | None = None,
    seed: int = 0,
    propagation: str = "fixed_model",
    mbrl_ensemble_size: int | None = None,
) -> dict[str, Any]:
    """Time planning steps of ours and of mbrl-lib's PETS agent at its cartpole sizes.

    :param repeats: timed rounds (one step of each per round), after one warm-up round.
    :param threads: torch threads for the run (restored after); ``None`` keeps the current.
    :param seed: seed of the weights, the data of the normalizer and the observation.
    :param propagation: mbrl's propagation: ``"fixed_model"`` (TS-infinity, as ours) or
        ``"random_model"`` (TS-1, the value in their ``gaussian_mlp_ensemble.yaml``).
    :param mbrl_ensemble_size: members of mbrl's ensemble; ``None`` keeps their 7 (of which
        5 elites plan); 5 gives an ensemble without elite selection. Ours has as many members
        as mbrl plans with.
    :return: sizes, ``ours_seconds_per_step`` and ``mbrl_seconds_per_step`` (medians, with
        every round's under ``*_all``), ``speedup`` (mbrl / ours), ``*_model_steps_per_s``
        (population x particles x horizon x iterations per second), the check
        ``dynamics_max_abs_diff``, and the machine (torch and mbrl versions, threads, CPU,
        load average before and after).
    :raises ValueError: ``mbrl_ensemble_size`` cannot share out mbrl's particles.
    :raises ImportError: mbrl-lib is not installed (the message gives the install command).
    """
    check_mbrl_ensemble_size(mbrl_ensemble_size)
    try:
        import mbrl
        import mbrl.planning  # noqa: F401  (fails here, not midway, without its dependencies)
    except ImportError as err:
        raise ImportError(f"bench_mbrl needs mbrl-lib 0.2.0 ({err}); install: {INSTALL}") from err

    previous_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        rng = np.random.default_rng(seed)
        # Stand-in transition data (float64, as their replay buffer keeps it) for the
        # normalizer, and one observation near upright to plan from.
        obs_data = rng.normal(0.0, [0.5, 0.5, 0.05, 0.5], size=(1000, 4))
        act_data = rng.uniform(-1.0, 1.0, size=(1000, 1))
        agent, mbrl_model, cfg = _build_mbrl(
            propagation, mbrl_ensemble_size, (obs_data, act_data), seed
        )
        ours, dynamics = _build_ours(mbrl_model, cfg)
        check = _same_function(mbrl_model, dynamics, np.hstack((obs_data, act_data))[:256])
        obs = rng.normal(0.0, 0.05, size=4).astype(np.float32)
        obs_t = torch.as_tensor(obs)

        # As in their loop: reset once at the start of an episode, then warm-started steps.
        agent.reset()
        ours.reset()
        times: dict[str, list[float]] = {"ours": [], "mbrl": []}
        load_before = _load_avg()
        for round_ in range(repeats + 1):  # round 0 warms up
            t_ours = _timed(lambda: ours.plan(obs_t))
            t_mbrl = _timed(lambda: agent.act(obs))
            if round_:
                times["ours"].append(t_ours)
                times["mbrl"].append(t_mbrl)
        load_after = _load_avg()
        used_threads = torch.get_num_threads()
    finally:
        torch.set_num_threads(previous_threads)

    c = ours.config
    model_steps = c.population * c.particles * c.horizon * c.iterations
    ours_s, mbrl_s = statistics.median(times["ours"]), statistics.median(times["mbrl"])
    gmlp = mbrl_model.model
    return {
        "obs_dim": gmlp.out_size,
        "act_dim": gmlp.in_size - gmlp.out_size,
        "hidden": list(dynamics.hidden),
        "reward_hidden_ours": list(REWARD_HIDDEN),
        "mbrl_ensemble_size": gmlp.num_members,
        "members_planning": dynamics.ensemble_size,
        "mbrl_propagation": propagation,
        "population": c.population,
        "elites": c.num_elites,
        "iterations": c.iterations,
        "horizon": c.horizon,
        "particles": c.particles,
        "repeats": repeats,
        "ours_seconds_per_step": ours_s,
        "ours_seconds_per_step_all": times["ours"],
        "mbrl_seconds_per_step": mbrl_s,
        "mbrl_seconds_per_step_all": times["mbrl"],
        "speedup": mbrl_s / ours_s,
        "ours_model_steps_per_s": model_steps / ours_s,
        "mbrl_model_steps_per_s": model_steps / mbrl_s,
        "dynamics_max_abs_diff": check,
        "threads": used_threads,
        "torch": torch.__version__,
        "mbrl": mbrl.__version__,
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "load_average_before": load_before,
        "load_average_after": load_after,
    }
