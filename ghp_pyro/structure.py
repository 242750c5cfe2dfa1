"""What a GHP-MDP structure is: the contract between the Pyro models, inference and planner.

Perez, Such, Karaletsos, "Generalized Hidden Parameter MDPs", AAAI 2020, Section 3. A
*structure* is a Pyro model of transitions ``p(s' | s, a, z_dyn) p(r | s, a, s', z_rew) p(z)``
whose dynamics and reward are Gaussian ensembles (:mod:`ghp_pyro.nets`) and whose latents
``z`` stand for the hidden parameters of each task, plated over task contexts (one latent per
task for the joint model, one per factor value for the structured model).

To write one, subclass :class:`Structure` and implement

- :meth:`Structure.latent_dims`: the sizes of the latent inputs of the dynamics and reward
  nets, and
- :meth:`Structure.model`: sample latents with ``pyro.plate`` over ``batch.num_contexts[name]``
  and ``pyro.sample``, pick each row's latent with ``batch.select``, and hand the per-row
  latents to :meth:`Structure.likelihood`.

Everything else is derived: the guides (a diagonal Gaussian per latent site, shared by all
ensemble members, via :class:`~ghp_pyro.guides.LatentGuide`, an
:class:`~pyro.infer.autoguide.AutoNormal`), the test-task latents for adaptation (the same
model on the single context of a test task, with a fresh guide at the prior: both built by
:mod:`ghp_pyro.guides`), and :meth:`Structure.latents`, the per-particle samples the planner
consumes. A structure's model is checked against this contract when it is built
(:mod:`ghp_pyro.structure_checks`).
"""

from __future__ import annotations

import gc
import weakref
from abc import abstractmethod
from contextlib import nullcontext
from dataclasses import dataclass

import pyro
import pyro.distributions as dist
import torch
from pyro import poutine
from pyro.nn import PyroModule, pyro_method

from ghp_pyro import validation
from ghp_pyro.buffer import Context, TransitionBatch, context_sizes
from ghp_pyro.envs.families import Task, TaskFamily

# The guides live in ghp_pyro.guides, the checks of a user's structure and their error in
# ghp_pyro.structure_checks; the names imported "as" themselves are only re-exported (users'
# structure files, saved runs and other modules import them from here).
from ghp_pyro.guides import LatentGuide, reset_test_latents, setup_guides
from ghp_pyro.guides import TestTimeGuide as TestTimeGuide
from ghp_pyro.nets import GaussianEnsemble
from ghp_pyro.structure_checks import REQUIRED as REQUIRED
from ghp_pyro.structure_checks import RESERVED_PLATES as RESERVED_PLATES
from ghp_pyro.structure_checks import RESERVED_SITES as RESERVED_SITES
from ghp_pyro.structure_checks import StructureError, check_latent_sizes, check_on_a_minibatch
from ghp_pyro.structure_checks import check_structure_class as _check_structure_class
from ghp_pyro.structure_checks import first_line as first_line


@dataclass
class ModelConfig:
    """Sizes of a structure's nets and latents.

    :param ensemble_size: members per ensemble (the paper's M = 5).
    :param dynamics_hidden: hidden layer sizes of the dynamics net (paper: 3 x 256).
    :param reward_hidden: hidden layer sizes of the reward net (paper: 1 x 32).
    :param latent_dim: latent dimensions per factor of variation (paper: 4), or a mapping from
        each factor's name to its own size, e.g. ``{pole_length: 2, action_scale: 2, goal_x:
        4}`` (read through :meth:`Structure.factor_latent_dim`).
    :param guide_init_scale: initial posterior std of the training latents.
    :param heteroscedastic_reward: whether the reward net predicts its log-variance from the
        inputs (as the dynamics net does) or learns one per member; see
        :class:`~ghp_pyro.nets.GaussianEnsemble`.
    :param reward_log_offset: ``None``: a Gaussian likelihood of the reward. ``c > 0``: of
        ``log(r + c)`` (a :class:`~ghp_pyro.likelihoods.ShiftedLogNormal` over ``r``, which
        must stay above ``-c``), so that the small rewards far from a narrow goal, which a
        Gaussian fits as zero, stay apart: the planner's signal there (``docs/RESULTS.md``).
    """

    ensemble_size: int = 5
    dynamics_hidden: tuple[int, ...] = (64, 64)
    reward_hidden: tuple[int, ...] = (32,)
    latent_dim: int | dict[str, int] = 4
    guide_init_scale: float = 0.1
    heteroscedastic_reward: bool = True
    reward_log_offset: float | None = None

    def __post_init__(self) -> None:
        validation.at_least(self, 1, "ensemble_size")
        if isinstance(self.latent_dim, dict):
            for factor, size in self.latent_dim.items():
                if not isinstance(size, int) or isinstance(size, bool) or size < 1:
                    raise ValueError(f"latent_dim of {factor} must be an integer >= 1, got "
                                     f"{size!r}")
        else:
            validation.at_least(self, 1, "latent_dim")
        validation.layer_sizes(self, "dynamics_hidden", "reward_hidden")
        validation.positive(self, "guide_init_scale")
        validation.flag(self, "heteroscedastic_reward")
        if self.reward_log_offset is not None:
            validation.positive(self, "reward_log_offset")


_LIVE: weakref.WeakValueDictionary[str, Structure] = weakref.WeakValueDictionary()


def _free_name(base: str) -> str:
    """``base``, or ``base_2``, ``base_3``, ... if a live structure already has that name."""
    if base in _LIVE:
        gc.collect()  # a dropped structure lives on in its reference cycles until collected
    name, k = base, 1
    while name in _LIVE:
        k += 1
        name = f"{base}_{k}"
    return name


class _FinishedAfterInit(type(PyroModule)):
    """Builds a structure's nets and guides once its whole ``__init__`` has run, so that a
    subclass's own settings and parameters (set after ``super().__init__()``) exist when the
    model first runs."""

    def __call__(cls, *args, **kwargs):
        structure = super().__call__(*args, **kwargs)
        structure._finish_setup()
        return structure


class Structure(PyroModule, metaclass=_FinishedAfterInit):
    """Base class of every GHP-MDP structure; see the module docstring for the contract.

    A subclass may take settings of its own (``structure_args`` in a run's config) and declare
    learned parameters of its model, e.g. a prior scale ``self.sigma = PyroParam(...)``, in its
    ``__init__`` after ``super().__init__(...)``: they are trained with the nets (without their
    weight decay), checkpointed and restored. The nets and guides are built, and the model
    checked, when the whole ``__init__`` has run.

    :param family: the task family.
    :param tasks: the training tasks (the ``"task"`` plate, in order).
    :param obs_dim: observation size.
    :param act_dim: action size.
    :param config: net and latent sizes.
    :param name: the Pyro name of the module (default: the class name, lower case).
    """

    #: plates of the model: ``members`` at dim -2 and ``transitions`` (or a context) at -1
    max_plate_nesting = 2

    #: global latent sites (outside every plate) that test-time inference refits, from their
    #: prior, instead of keeping their trained posterior (the default for a global site)
    refit_at_test: tuple[str, ...] = ()

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        # A subclass's model reads its own PyroParams (a learned prior scale): as a
        # pyro_method it runs inside the module's Pyro context, so that each read is a
        # pyro.param statement SVI sees and trains (a plain method would read the initial
        # value, untrained, and no error would say so).
        model = cls.__dict__.get("model")
        if callable(model) and not getattr(model, "__isabstractmethod__", False) and not getattr(
                model, "_runs_in_pyro_context", False):
            wrapped = pyro_method(model)
            wrapped._runs_in_pyro_context = True
            cls.model = wrapped

    def __init__(
        self,
        family: TaskFamily,
        tasks: list[Task],
        obs_dim: int,
        act_dim: int,
        config: ModelConfig | None = None,
        name: str | None = None,
    ) -> None:
        check_structure_class(type(self), type(self).__module__)
        # The Pyro name prefixes every parameter in the global store, so two live modules with
        # one name would read each other's weights (two runs loaded side by side, or the
        # Specialist's per-task models): a name in use gets a suffix.
        self.base_name = name or type(self).__name__.lower()
        super().__init__(name=_free_name(self.base_name))
        _LIVE[self._pyro_name] = self
        self.family = family
        self.tasks = list(tasks)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.config = config or ModelConfig()
        self._captured: dict[str, torch.Tensor | None] | None = None
        self.test_tasks = 1  # test tasks adapted together, each its own context
        self.global_sites: tuple[str, ...] = ()

    def _finish_setup(self) -> None:
        d_dyn, d_rew = self.latent_dims()
        c = self.config
        self.dynamics = GaussianEnsemble(
            (self.obs_dim, self.act_dim), d_dyn, self.obs_dim, c.dynamics_hidden,
            c.ensemble_size
        )
        self.reward = GaussianEnsemble(
            (self.obs_dim, self.act_dim, self.obs_dim), d_rew, 1, c.reward_hidden,
            c.ensemble_size, heteroscedastic=c.heteroscedastic_reward,
            log_offset=c.reward_log_offset,
        )
        self.guide = LatentGuide(self.model, init_scale=c.guide_init_scale)
        self._setup_guides()
        check_on_a_minibatch(self)

    # What a subclass writes ------------------------------------------------------------
    @abstractmethod
    def latent_dims(self) -> tuple[int, int]:
        """Sizes ``(d_dynamics, d_reward)`` of the latent inputs of the two nets (0: none)."""

    @abstractmethod
    def model(self, batch: TransitionBatch) -> None:
        """The Pyro model of a minibatch: sample the latents, then call :meth:`likelihood`."""

    # The shared likelihood ------------------------------------------------------------
    def likelihood(
        self,
        batch: TransitionBatch,
        z_dynamics: torch.Tensor | None = None,
        z_reward: torch.Tensor | None = None,
    ) -> None:
        """Observe the minibatch's state deltas and rewards given each row's latents.

        Each member sees its own bootstrap rows; the ``members`` plate is scaled by ``1/E`` so
        the data count once against the KL, and the subsampled ``transitions`` plate scales a
        minibatch up to the full data. PETS' log-variance bound penalty is summed over the
        members, once per transition of the full data.

        :param z_dynamics: ``[..., E, B, d_dyn]`` latents of the dynamics net, or ``None``.
        :param z_reward: ``[..., E, B, d_rew]`` latents of the reward net, or ``None``.
        """
        if batch.probe:  # latents() or the first run: read the latents, observe nothing
            check_latent_sizes(self, z_dynamics, z_reward)  # (not per SVI step: shapes are fixed)
            self._captured = {"dynamics": z_dynamics, "reward": z_reward}
            return
        pyro.factor(
            "logvar_bounds",
            -batch.num_data * (self.dynamics.logvar_bound_penalty()
                               + self.reward.logvar_bound_penalty()),
        )
        members = batch.ensemble_size
        # Rows of several test tasks weigh by their own task's N_t / B_t (see TransitionBatch).
        row_weight = (nullcontext() if batch.row_weight is None
                      else poutine.scale(scale=batch.row_weight))
        with (
            pyro.plate("members", members, dim=-2),
            poutine.scale(scale=1.0 / members),
            pyro.plate("transitions", batch.num_data, subsample=batch.positions, dim=-1),
            row_weight,
        ):
            mean, logvar = self.dynamics((batch.obs, batch.act), z_dynamics)
            pyro.sample(
                "delta",
                dist.Normal(mean, torch.exp(0.5 * logvar)).to_event(1),
                obs=batch.next_obs - batch.obs,
            )
            r_mean, r_logvar = self.reward((batch.obs, batch.act, batch.next_obs), z_reward)
            pyro.sample(
                "reward",
                self.reward.distribution(r_mean.squeeze(-1), r_logvar.squeeze(-1)),
                obs=batch.reward,
            )

    def factor_latent_dim(self, factor: str) -> int:
        """The latent size of ``factor`` from ``config.latent_dim``: the one size of all
        factors, or the factor's entry of a mapping (which must name every factor and only
        the family's)."""
        sizes = self.config.latent_dim
        if not isinstance(sizes, dict):
            return int(sizes)
        names = [f.name for f in self.family.factors]
        unknown = sorted(set(sizes) - set(names))
        missing = [n for n in names if n not in sizes]
        if unknown or missing:
            problem = (f"names no factor {', '.join(unknown)}" if unknown
                       else f"lacks {', '.join(missing)}")
            raise StructureError(f"model.latent_dim {problem}; give every factor of "
                                 f"{self.family.name} a size: {', '.join(names)}")
        return int(sizes[factor])

    def standard_normal(self, dim: int) -> dist.Distribution:
        """The prior ``N(0, I)`` of a ``dim``-dimensional latent, on the nets' device."""
        loc = self.dynamics.input_loc.new_zeros(dim)
        return dist.Normal(loc, 1.0).to_event(1)

    # Guides, contexts and the planner's latents -----------------------------------------
    @property
    def has_latents(self) -> bool:
        return any(self.latent_dims())

    def context_sizes(self) -> dict[str, int]:
        return context_sizes(self.family, self.tasks)

    def _probe(self, context: Context | list[Context]) -> TransitionBatch:
        return TransitionBatch.probe_for(context, self.obs_dim, self.act_dim).to(
            self.dynamics.input_loc.device
        )

    @torch.no_grad()
    def _setup_guides(self) -> None:
        """Create the guides' parameters now, so a state_dict can be loaded into them
        (:func:`ghp_pyro.guides.setup_guides`).

        This is the model's first run: a model that does not follow the interface fails here,
        with a :class:`StructureError` that says how.
        """
        setup_guides(self)

    def reset_test_latents(self, num_tasks: int = 1) -> None:
        """Put the test tasks' latents back at the prior (the start of test-time inference),
        for ``num_tasks`` test tasks adapted together (``Context.test(family, i, num_tasks)``
        is the ``i``-th one's context); the global sites keep the trained posterior."""
        reset_test_latents(self, num_tasks)

    @torch.no_grad()
    def latents(self, context: Context, num_particles: int) -> dict[str, torch.Tensor]:
        """Independent guide samples for one task, one per particle, keyed by the net.

        :param context: a training task's context, or ``Context.test(family)`` for the
            adapted test task.
        :returns: ``{"dynamics": [P, d_dyn], "reward": [P, d_rew]}`` plain tensors.
        """
        return {k: v[0] for k, v in self.latents_of([context], num_particles).items()}

    @torch.no_grad()
    def latents_of(self, contexts: list[Context], num_particles: int,
                   fixed: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """Independent guide samples for several tasks at once (one trace of guide and model
        for all), ``num_particles`` per task, keyed by the net.

        Each task's samples are its own: tasks that share a factor value get independent
        draws of its latent, as if each had been sampled alone.

        :param contexts: training tasks' contexts, or test tasks' (one guide each).
        :param fixed: values of latent sites to use instead of the guide's draws, e.g.
            ``{"z_goal_x": tensor([0.3, -1.0])}`` (broadcast over particles and contexts).
        :returns: ``{"dynamics": [T, P, d_dyn], "reward": [T, P, d_rew]}`` plain tensors.
        """
        probe = self._probe(contexts)
        guide = self.test_guide if contexts[0].is_test else self.guide
        tasks, n = len(contexts), len(contexts) * num_particles

        def sample() -> None:
            with pyro.plate("particles", n, dim=-(self.max_plate_nesting + 1)):
                guide_trace = poutine.trace(guide).get_trace(probe)
                for site, value in (fixed or {}).items():
                    drawn = guide_trace.nodes[site]["value"]
                    guide_trace.nodes[site]["value"] = value.to(drawn).expand_as(drawn)
                poutine.replay(self.model, trace=guide_trace)(probe)

        poutine.block(sample)()  # invisible to any enclosing trace
        captured, self._captured = self._captured, None
        out = {}
        own = torch.arange(tasks)
        for part, d in zip(("dynamics", "reward"), self.latent_dims()):
            z = captured[part]
            if z is None or d == 0:
                out[part] = probe.obs.new_zeros(tasks, num_particles, 0)
            else:
                # Task t takes particles t * P ... (t + 1) * P - 1 of its own row.
                z = z.expand(n, *z.shape[1:]).reshape(tasks, num_particles, tasks, d)
                out[part] = z[own, :, own]
        return out

    def posterior(self, test: bool = False) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """Per latent site, the guide's ``(loc, scale)``, each ``[contexts, d]``."""
        guide = self.test_guide if test else self.guide
        out = {}
        for site in guide.prototype_trace.nodes.values():
            if site["type"] == "sample" and not site["is_observed"]:
                loc, scale = guide._get_loc_and_scale(site["name"])
                out[site["name"]] = (loc.detach().clone(), scale.detach().clone())
        return out


def cat_or_none(parts: list[torch.Tensor]) -> torch.Tensor | None:
    """Concatenate per-row latents along the feature dim; ``None`` when there are none."""
    return torch.cat(parts, dim=-1) if parts else None


def check_structure_class(obj: object, origin: str) -> type[Structure]:
    """Check that ``obj`` is a usable :class:`Structure` subclass; raise a clear error if not
    (:func:`ghp_pyro.structure_checks.check_structure_class`)."""
    return _check_structure_class(obj, origin, Structure)
