"""The guides of a structure's latents: the training guide, the test tasks' guide, their set-up.

Perez, Such, Karaletsos, "Generalized Hidden Parameter MDPs", AAAI 2020, Section 3.3: the
posterior of each latent is a diagonal Gaussian, shared by all ensemble members, fitted with
the nets during training (:class:`LatentGuide`, an :class:`~pyro.infer.autoguide.AutoNormal`);
at test time the latents of an unseen task get a fresh guide at the prior and alone are fitted,
with the nets frozen (:class:`TestTimeGuide`).

The functions here build both guides of a :class:`~ghp_pyro.structure.Structure` (passed in,
never imported: the structure calls them): :func:`setup_guides` at construction, the model's
first run, and :func:`reset_test_latents` at the start of every test-time inference.
"""

from __future__ import annotations

from collections.abc import Collection
from contextlib import ExitStack
from operator import attrgetter

import pyro
import pyro.distributions as dist
import torch
from pyro import poutine
from pyro.distributions.transforms import biject_to
from pyro.infer.autoguide import AutoNormal
from pyro.infer.autoguide.initialization import init_to_mean
from pyro.infer.autoguide.utils import deep_setattr
from pyro.nn import PyroModule, PyroParam
from torch.distributions import transform_to

from ghp_pyro.buffer import Context, TransitionBatch
from ghp_pyro.structure_checks import check_first_run, check_refit_at_test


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

    def latent_shapes(self) -> dict[str, tuple[torch.Size, int]]:
        """Each latent site's shape and event dims: the global ones' and the fresh ones'."""
        out = {name: (self._trained._get_loc_and_scale(name)[0].shape,
                      self._trained._event_dims[name]) for name in self.global_sites}
        for name, _ in self.prototype_trace.iter_stochastic_nodes():
            out[name] = (self._get_loc_and_scale(name)[0].shape, self._event_dims[name])
        return out

    @torch.no_grad()
    def draws(self, eps: dict[str, torch.Tensor], from_prior: Collection[str] = ()
              ) -> dict[str, torch.Tensor]:
        """Every latent's value from the standard normal draws ``eps`` (each of its shape,
        :meth:`latent_shapes`, with leading sample dims): the global sites' from the trained
        guide, the fresh ones' from this guide, or, for the sites ``from_prior``, from where
        this guide started (their prior)."""
        values = {}
        for name in self.global_sites:  # (sampled as Normals: sample_globals)
            loc, scale = self._trained._get_loc_and_scale(name)
            values[name] = loc + scale * eps[name]
        for name, site in self.prototype_trace.iter_stochastic_nodes():
            if name in from_prior:
                loc = self._initial["locs", name]
                scale = transform_to(self.scale_constraint)(self._initial["scales", name])
            else:
                loc, scale = self._get_loc_and_scale(name)
            values[name] = biject_to(site["fn"].support)(loc + scale * eps[name])
        return values

    def task_rows(self) -> dict[torch.Tensor, int]:
        """Each parameter (unconstrained) of a site under a plate -> the dim of its rows, one
        per test task (the context plates are at the batch's last dim); a site outside every
        plate (shared by the tasks) is not named."""
        rows = {}
        for name, site in self.prototype_trace.iter_stochastic_nodes():
            if not any(f.vectorized for f in site["cond_indep_stack"]):
                continue
            for part in ("locs", "scales"):
                param = getattr(getattr(self, part), name + "_unconstrained")
                rows[param] = param.dim() - self._event_dims[name] - 1
        return rows

    @torch.no_grad()
    def reset_rows(self, sites: list[str], index: int) -> list[torch.Tensor]:
        """Put test task ``index``'s loc and scale of ``sites`` back where they started (at
        their prior); a site shared by the tasks, outside every plate, all of it. Returns
        the parameters touched (unconstrained), whose optimizer state the caller resets."""
        rows = {id(p): dim for p, dim in self.task_rows().items()}
        touched = []
        for part in ("locs", "scales"):
            for name in sites:
                param = getattr(getattr(self, part), name + "_unconstrained")
                initial = self._initial[part, name]
                if id(param) in rows:
                    dim = rows[id(param)]
                    param.select(dim, index).copy_(initial.select(dim, index))
                else:
                    param.copy_(initial)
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



def _is_real(support: dist.constraints.Constraint) -> bool:
    """Whether a support is the reals (of any event shape)."""
    while isinstance(support, dist.constraints.independent):
        support = support.base_constraint
    return support is dist.constraints.real


def setup_guides(structure: PyroModule) -> None:
    """Create the guides' parameters now, so a state_dict can be loaded into them.

    This is the model's first run: a model that does not follow the interface fails here,
    with a :class:`~ghp_pyro.structure_checks.StructureError` that says how. The training
    guide is run first (its parameters are created in the order of the model's sites), then
    the global sites are told apart and the test tasks' guide is built at the prior.

    :param structure: the :class:`~ghp_pyro.structure.Structure`, its nets and training guide
        built.
    """
    train_ctx = Context({k: 0 for k in structure.context_sizes()}, structure.context_sizes())
    check_first_run(structure, train_ctx)
    unplated = tuple(site_name for site_name, site
                     in structure.guide.prototype_trace.iter_stochastic_nodes()
                     if not any(f.vectorized for f in site["cond_indep_stack"]))
    check_refit_at_test(structure, unplated)
    structure._unplated_sites = unplated
    structure.global_sites = tuple(s for s in unplated if s not in structure.refit_at_test)
    build_test_guide(structure)


def build_test_guide(structure: PyroModule) -> None:
    """Fresh test-task latents at their prior; the global sites keep the trained
    posterior (:class:`TestTimeGuide`).

    :param structure: the :class:`~ghp_pyro.structure.Structure`; its ``test_guide`` is set,
        for ``structure.test_tasks`` test tasks.
    """
    frozen_model = poutine.block(structure.model, hide_types=["param"])
    structure.test_guide = TestTimeGuide(frozen_model, structure.guide, structure.global_sites)
    probe = structure._probe(Context.test(structure.family, count=structure.test_tasks))
    structure.test_guide.start_at_prior(frozen_model, probe, structure.max_plate_nesting,
                                        exact=not structure._unplated_sites)


def reset_test_latents(structure: PyroModule, num_tasks: int = 1) -> None:
    """Put the test tasks' latents back at the prior (the start of test-time inference),
    for ``num_tasks`` test tasks adapted together; the global sites keep the trained
    posterior.

    :param structure: the :class:`~ghp_pyro.structure.Structure` whose ``test_guide`` is
        rebuilt (its old parameters leave Pyro's param store first).
    :param num_tasks: test tasks adapted together, each its own context.
    """
    store = pyro.get_param_store()
    prefix = structure.test_guide._pyro_name + "."
    for name in [n for n in store.keys() if n.startswith(prefix)]:
        del store[name]
    structure.test_tasks = int(num_tasks)
    build_test_guide(structure)
