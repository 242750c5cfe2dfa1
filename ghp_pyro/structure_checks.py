"""The checks of a user's structure against the interface, each failure one line.

Perez, Such, Karaletsos, "Generalized Hidden Parameter MDPs", AAAI 2020, Section 3: a
structure is a Pyro model of transitions given the latents of each task, written by the user
(a subclass of :class:`~ghp_pyro.structure.Structure`). A model that does not follow the
interface would otherwise fail deep inside Pyro, minutes into a fit, or not at all (a latent
the nets ignore, a parameter never checkpointed): the checks here run when a structure is
built and raise a :class:`StructureError` that says what is wrong. They receive the
structure (never importing its module, which calls them): :func:`check_structure_class` for
the class, :func:`check_first_run` and :func:`check_latent_sizes` on the model's first run
(:func:`check_sites`: reserved names, parameters outside the module;
:func:`check_refit_at_test`), and :func:`check_on_a_minibatch`, the whole ELBO once on a
minibatch of zeros.
"""

from __future__ import annotations

import math

import pyro
import torch
from pyro import poutine
from pyro.infer import Trace_ELBO
from pyro.nn import PyroModule

from ghp_pyro.buffer import Context, TransitionBatch


class StructureError(TypeError):
    """A structure (or a user's structure file) that does not follow the interface."""


#: names the base model uses: a structure's own sites and plates must not take them
RESERVED_SITES = ("delta", "reward", "logvar_bounds")
RESERVED_PLATES = ("members", "transitions", "particles", "prior_predictive")

#: the methods every structure writes
REQUIRED = ("latent_dims", "model")


def first_line(error: BaseException) -> str:
    """The first line of an error's message (a user's code: one line to show)."""
    text = str(error).strip()
    return text.splitlines()[0] if text else "(no message)"


def check_structure_class(obj: object, origin: str, base: type) -> type:
    """Check that ``obj`` is a usable subclass of ``base`` (the
    :class:`~ghp_pyro.structure.Structure` class); raise a clear error if not.

    :param origin: where ``obj`` comes from (a module or file), to start the message with.
    :raises StructureError: saying what is wrong.
    """
    if not (isinstance(obj, type) and issubclass(obj, base)):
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


def check_latent_sizes(structure: PyroModule, z_dynamics: torch.Tensor | None,
                       z_reward: torch.Tensor | None) -> None:
    """Check that the latents ``structure.model`` passes its nets have the sizes of
    ``latent_dims()``.

    :raises StructureError: naming the net whose latent has the wrong size.
    """
    # A latent the net has no inputs for would be dropped without a word.
    for part, z, net in (("dynamics", z_dynamics, structure.dynamics),
                         ("reward", z_reward, structure.reward)):
        given = 0 if z is None else z.shape[-1]
        if given != net.latent_dim:
            raise StructureError(
                f"{type(structure).__name__}.model passes the {part} net a latent of size "
                f"{given}, but latent_dims() gives it {net.latent_dim} latent inputs")


def check_first_run(structure: PyroModule, train_ctx: Context) -> None:
    """The model's first run, through the training guide (which creates the guide's
    parameters), then once more for its own ``param`` statements, which :func:`check_sites`
    checks with the latent sites.

    :param structure: the :class:`~ghp_pyro.structure.Structure`, its nets and training guide
        built.
    :param train_ctx: a training context (every plate's first value), to probe the model with.
    :raises StructureError: the model's first error in one line, or what it does not follow.
    """
    name = type(structure).__name__
    structure._captured = None
    try:
        structure.guide(structure._probe(train_ctx))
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
    if structure._captured is None:
        raise StructureError(f"{name}.model never calls self.likelihood(batch, "
                             "z_dynamics, z_reward), so nothing is observed")
    structure._captured = None
    with poutine.block():  # the model's own param statements (the guide's trace hides them)
        params = poutine.trace(structure.model, param_only=True).get_trace(
            structure._probe(train_ctx))
    structure._captured = None
    check_sites(structure, structure.guide.prototype_trace, params)


def check_sites(structure: PyroModule, prototype: poutine.Trace,
                params: poutine.Trace) -> None:
    """Check the model's sites: no ``pyro.param`` outside the structure's module, no reserved
    site or plate name.

    :param prototype: the training guide's prototype trace of the model (the latent sites).
    :param params: the model's trace of its ``param`` statements.
    :raises StructureError: naming the site or plate.
    """
    name = type(structure).__name__
    own = structure._pyro_name + "."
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


def check_refit_at_test(structure: PyroModule, unplated: tuple[str, ...]) -> None:
    """Check that ``structure.refit_at_test`` names only global latent sites.

    :param unplated: the model's global latent sites (outside every plate).
    :raises StructureError: naming the sites that are not global ones.
    """
    unknown = [s for s in structure.refit_at_test if s not in unplated]
    if unknown:
        raise StructureError(
            f"{type(structure).__name__}.refit_at_test names {', '.join(map(repr, unknown))}, "
            f"not a global latent site of the model; global sites: "
            f"{', '.join(unplated) or '(none)'}")


def check_on_a_minibatch(structure: PyroModule) -> None:
    """Run the whole ELBO (model, guide and both nets) once on a minibatch of zeros, so
    that a shape error or a model that raises is one line at construction, not a traceback
    minutes into a fit.

    :raises StructureError: the ELBO's first error in one line, or a loss that is not finite.
    """
    e = structure.config.ensemble_size
    zeros = structure.dynamics.input_loc.new_zeros
    sizes = structure.context_sizes()
    batch = TransitionBatch(
        obs=zeros(e, 2, structure.obs_dim), act=zeros(e, 2, structure.act_dim),
        next_obs=zeros(e, 2, structure.obs_dim), reward=zeros(e, 2),
        contexts={k: torch.zeros(e, 2, dtype=torch.long, device=zeros(0).device)
                  for k in sizes},
        num_contexts=dict(sizes), num_data=2,
        positions=torch.arange(2, device=zeros(0).device))
    elbo = Trace_ELBO(num_particles=2, vectorize_particles=True,
                      max_plate_nesting=structure.max_plate_nesting)
    try:
        with torch.no_grad(), pyro.validation_enabled(False):
            loss = elbo.loss(structure.model, structure.guide, batch)
    except StructureError:
        raise
    except Exception as err:
        raise StructureError(f"{type(structure).__name__}.model fails on a minibatch: "
                             f"{type(err).__name__}: {first_line(err)}") from err
    if not math.isfinite(loss):
        raise StructureError(f"{type(structure).__name__}.model gives a loss of {loss} on a "
                             "minibatch of zeros")
