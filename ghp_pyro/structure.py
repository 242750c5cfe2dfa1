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
ensemble members, via :class:`LatentGuide`, an :class:`~pyro.infer.autoguide.AutoNormal`),
the test-task latents for adaptation (the same model on the single context of a test task,
with a fresh guide at the prior), and :meth:`Structure.latents`, the per-particle samples the
planner consumes.
"""

from __future__ import annotations

import gc
import math
import weakref
from abc import abstractmethod
from contextlib import ExitStack, nullcontext
from dataclasses import dataclass
from operator import attrgetter

import pyro
import pyro.distributions as dist
import torch
from pyro import poutine
from pyro.infer.autoguide import AutoNormal
from pyro.infer.autoguide.initialization import init_to_mean
from pyro.infer.autoguide.utils import deep_setattr
from pyro.nn import PyroModule, PyroParam, pyro_method

from ghp_pyro import validation
from ghp_pyro.buffer import Context, TransitionBatch, context_sizes
from ghp_pyro.envs.families import Task, TaskFamily
from ghp_pyro.nets import GaussianEnsemble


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
    """

    ensemble_size: int = 5
    dynamics_hidden: tuple[int, ...] = (64, 64)
    reward_hidden: tuple[int, ...] = (32,)
    latent_dim: int | dict[str, int] = 4
    guide_init_scale: float = 0.1
    heteroscedastic_reward: bool = True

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


class LatentGuide(AutoNormal):
    """:class:`~pyro.infer.autoguide.AutoNormal` that samples a latent of real support at its
    own site.

    ``AutoNormal`` samples every latent twice, an auxiliary ``Normal`` site in unconstrained
    space and a ``Delta`` at the model's site carrying the transform's log-density: for the
    real-valued latents of the structures the transform is the identity, so the pair is one
    ``Normal`` at the model's site, with the same draws, the same ELBO and half the sites per
    SVI step. Latents of other supports (a user's positive scale, say) keep ``AutoNormal``'s
    pair (all of a guide's latents do, when one has another support). Parameters, their
    names and initialization are ``AutoNormal``'s.
    """

    def _setup_prototype(self, *args, **kwargs) -> None:
        super()._setup_prototype(*args, **kwargs)
        # AutoNormal keeps each site's initial value as its loc; a value that is another
        # site's (a prior mean that is a global latent, through init_to_mean) would tie the
        # two locs to one storage, moving together in every step.
        for name, _ in self.prototype_trace.iter_stochastic_nodes():
            loc = attrgetter(name)(self.locs)
            deep_setattr(self.locs, name, PyroParam(loc.detach().clone(), dist.constraints.real,
                                                    self._event_dims[name]))
        # (once here, not per SVI step)
        self._latent_sites = list(self.prototype_trace.iter_stochastic_nodes())
        self._all_real = all(_is_real(site["fn"].support) for _, site in self._latent_sites)

    def forward(self, *args, **kwargs) -> dict[str, torch.Tensor]:
        if self.prototype_trace is None:
            self._setup_prototype(*args, **kwargs)
        if not self._all_real:
            return super().forward(*args, **kwargs)
        plates = self._create_plates(*args, **kwargs)
        result = {}
        for name, site in self._latent_sites:
            with ExitStack() as stack:
                for frame in site["cond_indep_stack"]:
                    if frame.vectorized:
                        stack.enter_context(plates[frame.name])
                loc, scale = self._get_loc_and_scale(name)
                result[name] = pyro.sample(
                    name, dist.Normal(loc, scale).to_event(self._event_dims[name]))
        return result


class TestTimeGuide(LatentGuide):
    """The guide of the test tasks' latents: fresh for every site under a plate, the trained
    posterior for the global ones.

    A latent site under a plate (``task``, ``<factor>_values``: one value per context) gets a
    fresh diagonal Gaussian per test context, started at its prior, or where that prior
    depends on global sites, at the moments of its prior predictive under their trained
    posterior; a global site (outside every plate, e.g. a population mean ``mu_f`` over a
    factor's values) is sampled from the trained guide and not refitted.

    :param model: the model with its parameters blocked (the nets stay frozen).
    :param trained: the training guide, whose posterior the global sites keep.
    :param global_sites: names of the global latent sites.
    """

    def __init__(self, model, trained: LatentGuide, global_sites: tuple[str, ...]) -> None:
        # (the locs and scales are set at the prior by start_at_prior)
        super().__init__(poutine.block(model, hide=list(global_sites)), init_loc_fn=init_to_mean,
                         init_scale=1.0)
        self.global_sites = tuple(global_sites)
        object.__setattr__(self, "_trained", trained)  # read, never a submodule of this one

    def sample_globals(self) -> dict[str, torch.Tensor]:
        """The global sites, drawn from the trained guide (its parameters untouched)."""
        out = {}
        with poutine.block(hide_types=["param"]):
            for name in self.global_sites:
                loc, scale = self._trained._get_loc_and_scale(name)
                event_dim = self._trained._event_dims[name]
                out[name] = pyro.sample(
                    name, dist.Normal(loc.detach(), scale.detach()).to_event(event_dim))
        return out

    def forward(self, *args, **kwargs) -> dict[str, torch.Tensor]:
        return {**self.sample_globals(), **super().forward(*args, **kwargs)}

    def median(self, *args, **kwargs) -> dict[str, torch.Tensor]:
        """Posterior medians of every latent site: the fresh ones', and the global ones' of
        the trained guide."""
        globals_ = {name: self._trained._get_loc_and_scale(name)[0].detach()
                    for name in self.global_sites}
        return {**globals_, **super().median(*args, **kwargs)}

    @torch.no_grad()
    def reset_rows(self, sites: list[str], index: int) -> list[torch.Tensor]:
        """Put test task ``index``'s loc and scale of ``sites`` back where they started (at
        their prior); returns the parameters touched (unconstrained), whose optimizer moments
        the caller resets."""
        touched = []
        for part in ("locs", "scales"):
            for name in sites:
                param = getattr(getattr(self, part), name + "_unconstrained")
                param[index] = self._initial[part, name][index]
                touched.append(param)
        return touched

    @torch.no_grad()
    def start_at_prior(self, model, probe: TransitionBatch, max_plate_nesting: int,
                       exact: bool, samples: int = 4096) -> None:
        """Set every fresh site's loc and scale to its prior's mean and std: ``exact``ly,
        from each prior's own moments, when no prior depends on another latent (no global
        sites), else by ``samples`` draws of ``model``'s prior given the kept global sites'
        trained posterior."""
        if self.prototype_trace is None:
            self._setup_prototype(probe)
        if exact:
            trace = poutine.trace(model).get_trace(probe)
            moments = {name: (trace.nodes[name]["fn"].mean, trace.nodes[name]["fn"].stddev)
                       for name, _ in self.prototype_trace.iter_stochastic_nodes()}
        else:
            rng = torch.get_rng_state()  # the test episodes' draws stay as without globals
            try:
                with pyro.plate("prior_predictive", samples, dim=-(max_plate_nesting + 1)):
                    globals_trace = poutine.trace(self.sample_globals).get_trace()
                    trace = poutine.trace(poutine.replay(model, trace=globals_trace)
                                          ).get_trace(probe)
            finally:
                torch.set_rng_state(rng)
            moments = {}
            for name, site in self.prototype_trace.iter_stochastic_nodes():
                value = trace.nodes[name]["value"].reshape(-1, *site["value"].shape)
                moments[name] = (value.mean(0), value.std(0))
        self._initial: dict[tuple[str, str], torch.Tensor] = {}
        for name, site in self.prototype_trace.iter_stochastic_nodes():
            loc, scale = moments[name]
            shape = site["value"].shape
            deep_setattr(self.locs, name, PyroParam(
                loc.expand(shape).clone(), dist.constraints.real, self._event_dims[name]))
            deep_setattr(self.scales, name, PyroParam(
                scale.expand(shape).clone(), self.scale_constraint, self._event_dims[name]))
            for part in ("locs", "scales"):  # (reset_rows puts them back)
                param = getattr(getattr(self, part), name + "_unconstrained")
                self._initial[part, name] = param.detach().clone()


def first_line(error: BaseException) -> str:
    """The first line of an error's message (a user's code: one line to show)."""
    text = str(error).strip()
    return text.splitlines()[0] if text else "(no message)"


def _is_real(support: dist.constraints.Constraint) -> bool:
    """Whether a support is the reals (of any event shape)."""
    while isinstance(support, dist.constraints.independent):
        support = support.base_constraint
    return support is dist.constraints.real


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


class StructureError(TypeError):
    """A structure (or a user's structure file) that does not follow the interface."""


class _FinishedAfterInit(type(PyroModule)):
    """Builds a structure's nets and guides once its whole ``__init__`` has run, so that a
    subclass's own settings and parameters (set after ``super().__init__()``) exist when the
    model first runs."""

    def __call__(cls, *args, **kwargs):
        structure = super().__call__(*args, **kwargs)
        structure._finish_setup()
        return structure


#: names the base model uses: a structure's own sites and plates must not take them
RESERVED_SITES = ("delta", "reward", "logvar_bounds")
RESERVED_PLATES = ("members", "transitions", "particles", "prior_predictive")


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
        )
        self.guide = LatentGuide(self.model, init_scale=c.guide_init_scale)
        self._setup_guides()
        self._check_on_a_minibatch()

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
            self._check_latent_sizes(z_dynamics, z_reward)  # (not per SVI step: shapes are fixed)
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
                dist.Normal(r_mean.squeeze(-1), torch.exp(0.5 * r_logvar.squeeze(-1))),
                obs=batch.reward,
            )

    def _check_latent_sizes(self, z_dynamics: torch.Tensor | None,
                            z_reward: torch.Tensor | None) -> None:
        # A latent the net has no inputs for would be dropped without a word.
        for part, z, net in (("dynamics", z_dynamics, self.dynamics),
                             ("reward", z_reward, self.reward)):
            given = 0 if z is None else z.shape[-1]
            if given != net.latent_dim:
                raise StructureError(
                    f"{type(self).__name__}.model passes the {part} net a latent of size "
                    f"{given}, but latent_dims() gives it {net.latent_dim} latent inputs")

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

    def _build_test_guide(self) -> None:
        """Fresh test-task latents at their prior; the global sites keep the trained
        posterior (:class:`TestTimeGuide`)."""
        frozen_model = poutine.block(self.model, hide_types=["param"])
        self.test_guide = TestTimeGuide(frozen_model, self.guide, self.global_sites)
        probe = self._probe(Context.test(self.family, count=self.test_tasks))
        self.test_guide.start_at_prior(frozen_model, probe, self.max_plate_nesting,
                                       exact=not self._unplated_sites)

    def _probe(self, context: Context | list[Context]) -> TransitionBatch:
        return TransitionBatch.probe_for(context, self.obs_dim, self.act_dim).to(
            self.dynamics.input_loc.device
        )

    @torch.no_grad()
    def _setup_guides(self) -> None:
        """Create the guides' parameters now, so a state_dict can be loaded into them.

        This is the model's first run: a model that does not follow the interface fails here,
        with a :class:`StructureError` that says how.
        """
        train_ctx = Context({k: 0 for k in self.context_sizes()}, self.context_sizes())
        name = type(self).__name__
        self._captured = None
        try:
            self.guide(self._probe(train_ctx))
        except KeyError as e:
            if e.args and e.args[0] not in train_ctx.sizes:
                raise StructureError(
                    f"{name}.model: no plate {e.args[0]!r} in the batch; valid: "
                    f"{', '.join(train_ctx.sizes)}") from e
            raise StructureError(f"{name}.model: KeyError: {e}") from e
        except StructureError:
            raise
        except ValueError as e:  # e.g. batch.select's check of a latent's shape
            raise StructureError(f"{name}.model: {str(e).splitlines()[0]}") from e
        except Exception as e:  # a user's model: its first error, in one line
            raise StructureError(f"{name}.model raises {type(e).__name__}: "
                                 f"{first_line(e)}") from e
        if self._captured is None:
            raise StructureError(f"{name}.model never calls self.likelihood(batch, "
                                 "z_dynamics, z_reward), so nothing is observed")
        self._captured = None
        with poutine.block():  # the model's own param statements (the guide's trace hides them)
            params = poutine.trace(self.model, param_only=True).get_trace(self._probe(train_ctx))
        self._captured = None
        self._check_sites(self.guide.prototype_trace, params)
        unplated = tuple(site_name for site_name, site
                         in self.guide.prototype_trace.iter_stochastic_nodes()
                         if not any(f.vectorized for f in site["cond_indep_stack"]))
        unknown = [s for s in self.refit_at_test if s not in unplated]
        if unknown:
            raise StructureError(
                f"{name}.refit_at_test names {', '.join(map(repr, unknown))}, not a global "
                f"latent site of the model; global sites: {', '.join(unplated) or '(none)'}")
        self._unplated_sites = unplated
        self.global_sites = tuple(s for s in unplated if s not in self.refit_at_test)
        self._build_test_guide()

    def _check_sites(self, prototype: poutine.Trace, params: poutine.Trace) -> None:
        name = type(self).__name__
        own = self._pyro_name + "."
        for site_name, site in params.nodes.items():
            if site["type"] == "param" and not site_name.startswith(own):
                raise StructureError(
                    f"{name}.model calls pyro.param({site_name!r}): a parameter outside the "
                    f"structure is neither checkpointed nor restored; declare it in __init__ as "
                    f"self.<name> = PyroParam(...) and read it as self.<name>")
        for site_name, site in prototype.iter_stochastic_nodes():
            if site_name in RESERVED_SITES:
                raise StructureError(f"{name}.model: site name {site_name!r} is reserved "
                                     f"(reserved: {', '.join(RESERVED_SITES)})")
            for frame in site["cond_indep_stack"]:
                if frame.name in RESERVED_PLATES:
                    raise StructureError(
                        f"{name}.model: plate name {frame.name!r} is reserved (reserved: "
                        f"{', '.join(RESERVED_PLATES)})")

    def _check_on_a_minibatch(self) -> None:
        """Run the whole ELBO (model, guide and both nets) once on a minibatch of zeros, so
        that a shape error or a model that raises is one line at construction, not a traceback
        minutes into a fit."""
        from pyro.infer import Trace_ELBO  # (inference imports this module)

        e = self.config.ensemble_size
        zeros = self.dynamics.input_loc.new_zeros
        sizes = self.context_sizes()
        batch = TransitionBatch(
            obs=zeros(e, 2, self.obs_dim), act=zeros(e, 2, self.act_dim),
            next_obs=zeros(e, 2, self.obs_dim), reward=zeros(e, 2),
            contexts={k: torch.zeros(e, 2, dtype=torch.long, device=zeros(0).device)
                      for k in sizes},
            num_contexts=dict(sizes), num_data=2,
            positions=torch.arange(2, device=zeros(0).device))
        elbo = Trace_ELBO(num_particles=2, vectorize_particles=True,
                          max_plate_nesting=self.max_plate_nesting)
        try:
            with torch.no_grad(), pyro.validation_enabled(False):
                loss = elbo.loss(self.model, self.guide, batch)
        except StructureError:
            raise
        except Exception as err:
            raise StructureError(f"{type(self).__name__}.model fails on a minibatch: "
                                 f"{type(err).__name__}: {first_line(err)}") from err
        if not math.isfinite(loss):
            raise StructureError(f"{type(self).__name__}.model gives a loss of {loss} on a "
                                 "minibatch of zeros")

    def reset_test_latents(self, num_tasks: int = 1) -> None:
        """Put the test tasks' latents back at the prior (the start of test-time inference),
        for ``num_tasks`` test tasks adapted together (``Context.test(family, i, num_tasks)``
        is the ``i``-th one's context); the global sites keep the trained posterior."""
        store = pyro.get_param_store()
        prefix = self.test_guide._pyro_name + "."
        for name in [n for n in store.keys() if n.startswith(prefix)]:
            del store[name]
        self.test_tasks = int(num_tasks)
        self._build_test_guide()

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


REQUIRED = ("latent_dims", "model")


def check_structure_class(obj: object, origin: str) -> type[Structure]:
    """Check that ``obj`` is a usable :class:`Structure` subclass; raise a clear error if not."""
    if not (isinstance(obj, type) and issubclass(obj, Structure)):
        raise StructureError(
            f"{origin}: STRUCTURE must be a subclass of ghp_pyro.structure.Structure, "
            f"got {obj!r}"
        )
    def written(name: str) -> bool:  # present and no longer the abstract placeholder
        attr = getattr(obj, name, None)
        return attr is not None and not getattr(attr, "__isabstractmethod__", False)

    missing = [m for m in REQUIRED if not written(m)]
    if missing:
        raise StructureError(f"{origin}: structure {obj.__name__} lacks {', '.join(missing)}")
    return obj
