"""The aggregation rules of the learners' critics and the chain a training config makes (FedSAC, paper Algorithm 2).

A rule is a :class:`jaxmg.rl.aggregation.CriticTransform` that maps the critics stacked on their leading owner
axis to the aggregate given back to every owner (each owner's row is what it keeps). Only critics are shared:
the trainer applies the chain to every agent's critic and target critic and leaves actors, temperatures and
optimizer states private. A new rule is one entry of ``AGGREGATORS``; one with hyperparameters registers a
transform built with them. :func:`aggregation_chain` puts a config's compromised owner
(:mod:`jaxmg.rl.poisoning`) and differential privacy (:mod:`jaxmg.rl.privacy`) before its rule.

The robust rules answer an owner whose critic is poisoned (a compromised owner):

- ``median``: the coordinate-wise median (Yin et al. 2018);
- ``trimmed``: the coordinate-wise mean after dropping the largest and the smallest value (one owner of three
  may lie; Yin et al. 2018);
- ``krum``: the critic closest to its nearest neighbours (Blanchard et al. 2017); it needs at least 2f + 3
  learners against f liars, five against one;
- ``geometric_median``: the point of least summed Euclidean distance, by Weiszfeld's iterations (Pillutla et al.
  2022, RFA);
- ``centered_clip``: the median plus the mean of every critic's deviation from it, each deviation clipped to
  the median deviation's length (centered clipping, Karimireddy et al. 2021, with a self-scaling radius).

``secagg`` is the mean through pairwise-masked critics (:mod:`jaxmg.rl.secure_aggregation`): the aggregation
step receives only masked vectors, so it cannot be robust (no rule above can read a critic it never sees).
``clipped_secagg`` is the compromise shipped for both: every owner's update (its critic minus the last
aggregate, which the rule keeps in its state) is clipped to the median of the owners' update lengths before the
masked sum, so a poisoned owner moves the mean by at most that length over the number of owners. The lengths are
revealed (one number per owner and round, not the critics), and the clipping must run in code the owner cannot
change (the secure-aggregation client, or a proof of the bound as in RoFL); here the one process plays every
client. ``norm_bounded`` is the same clipping before a plain mean (norm bounding, Sun et al. 2019), where the
aggregation may read the critics.

The rules that compare whole critics (Krum, the geometric median, centered clipping) read each learner's
critic as one vector (``jax.flatten_util.ravel_pytree``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, Protocol

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from jaxmg.rl import poisoning, privacy
from jaxmg.rl.aggregation import Critics, CriticTransform, chain, critic_transform, reference_transform
from jaxmg.rl.secure_aggregation import secure_mean

AGGREGATION_SEED = 7  # the rounds' keys (round_key)
WEISZFELD_ITERATIONS = 10
WEISZFELD_FLOOR = 1e-8  # a distance below which a point counts as on the median (Weiszfeld's singularity)


def _broadcast(rule: Callable[[jax.Array], jax.Array]) -> Callable[[Any], Any]:
    """A leaf-wise rule over axis 0, its result given back to every agent."""

    def aggregate(stacked: Any) -> Any:
        return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(rule(x), x.shape), stacked)

    return aggregate


def mean_over_agents(stacked: Any) -> Any:
    """Every leaf replaced by its mean over axis 0, broadcast back to all agents."""
    return _broadcast(lambda x: jnp.mean(x, axis=0))(stacked)


def coordinate_median(stacked: Any) -> Any:
    """Every coordinate replaced by its median over the agents."""
    return _broadcast(lambda x: jnp.median(x, axis=0))(stacked)


def trimmed_mean(stacked: Any, trimmed: int = 1) -> Any:
    """Every coordinate's mean over the agents after dropping its ``trimmed`` largest and smallest values."""

    def rule(x: jax.Array) -> jax.Array:
        n = x.shape[0]
        if n <= 2 * trimmed:
            raise ValueError(
                f"a trimmed mean that drops {trimmed} from each end needs more than {2 * trimmed} learners"
            )
        return jnp.mean(jnp.sort(x, axis=0)[trimmed : n - trimmed], axis=0)

    return _broadcast(rule)(stacked)


def _vector_rule(rule: Callable[[jax.Array], jax.Array]) -> Callable[[Any], Any]:
    """A rule on the (agents, parameters) matrix of whole critics, its vector given back to every agent."""

    def aggregate(stacked: Any) -> Any:
        rows = jax.vmap(lambda agent: ravel_pytree(agent)[0])(stacked)
        _, unravel = ravel_pytree(jax.tree_util.tree_map(lambda x: x[0], stacked))
        combined = unravel(rule(rows))
        return jax.tree_util.tree_map(lambda c, x: jnp.broadcast_to(c, x.shape), combined, stacked)

    return aggregate


def _krum(rows: jax.Array, byzantine: int, selected: int) -> jax.Array:
    n = rows.shape[0]
    neighbours = n - byzantine - 2
    if neighbours < 1 or selected > n - byzantine:
        raise ValueError(f"Krum needs at least {2 * byzantine + 3} learners against {byzantine} poisoned, got {n}")
    distances = jnp.sum((rows[:, None] - rows[None]) ** 2, axis=-1)
    others = jnp.sort(distances, axis=1)[:, 1 : 1 + neighbours]  # column 0: each row's distance to itself
    chosen = jnp.argsort(jnp.sum(others, axis=1))[:selected]
    return jnp.mean(rows[chosen], axis=0)


def krum(stacked: Any, byzantine: int = 1, selected: int = 1) -> Any:
    """Multi-Krum: the mean of the ``selected`` critics whose ``n - byzantine - 2`` nearest others lie closest."""
    return _vector_rule(functools.partial(_krum, byzantine=byzantine, selected=selected))(stacked)


def _weiszfeld(rows: jax.Array) -> jax.Array:
    def step(_, point):
        weights = 1.0 / jnp.maximum(jnp.linalg.norm(rows - point, axis=1), WEISZFELD_FLOOR)
        return weights @ rows / jnp.sum(weights)

    return jax.lax.fori_loop(0, WEISZFELD_ITERATIONS, step, jnp.median(rows, axis=0))


def geometric_median(stacked: Any) -> Any:
    """The geometric median of the critics, from the coordinate-wise median by Weiszfeld's iterations."""
    return _vector_rule(_weiszfeld)(stacked)


def _centered_clip(rows: jax.Array) -> jax.Array:
    center = jnp.median(rows, axis=0)
    deviation = rows - center
    length = jnp.linalg.norm(deviation, axis=1)
    radius = jnp.median(length)
    scale = jnp.minimum(1.0, radius / jnp.maximum(length, WEISZFELD_FLOOR))
    return center + jnp.mean(deviation * scale[:, None], axis=0)


def centered_clip(stacked: Any) -> Any:
    """The coordinate-wise median plus the mean deviation, each clipped to the median deviation's length."""
    return _vector_rule(_centered_clip)(stacked)


def clip_to_median_update(stacked: Any, reference: Any) -> Any:
    """Every owner's critic as ``reference`` (the last aggregate) plus its update clipped to the median of the
    owners' update lengths."""
    rows = jax.vmap(lambda agent: ravel_pytree(agent)[0])(stacked)
    centre, unravel = ravel_pytree(reference)
    updates = rows - centre
    lengths = jnp.linalg.norm(updates, axis=1)
    scale = jnp.minimum(1.0, jnp.median(lengths) / jnp.maximum(lengths, WEISZFELD_FLOOR))
    return jax.vmap(unravel)(centre + updates * scale[:, None])


def clipped_secure_mean(stacked: Any, reference: Any, key: jax.Array) -> Any:
    """The masked mean of the owners' critics after clipping each update (critic minus ``reference``, the last
    aggregate) to the median update length."""
    return secure_mean(clip_to_median_update(stacked, reference), key)


def norm_bound() -> CriticTransform:
    """Every owner's update clipped to the median update length (:func:`clip_to_median_update`), the last
    aggregate kept in the state: before a rule, it bounds how far one owner's update can pull the aggregate."""
    return reference_transform(lambda stacked, reference, key: clip_to_median_update(stacked, reference))


def rule(fn: Callable[[Any], Any]) -> CriticTransform:
    """The stateless transform of a rule ``fn(stacked) -> stacked`` that draws nothing."""
    return critic_transform(lambda stacked, key: fn(stacked))


def no_aggregation() -> CriticTransform:
    """Every agent keeps its own parameters (decentralized learning)."""
    return CriticTransform(lambda critics: (), lambda critics, state, key: (critics, state))


AGGREGATORS: dict[str, CriticTransform] = {
    "none": no_aggregation(),
    "mean": rule(mean_over_agents),
    "median": rule(coordinate_median),
    "trimmed": rule(functools.partial(trimmed_mean, trimmed=1)),
    "krum": rule(functools.partial(krum, byzantine=1, selected=1)),
    "geometric_median": rule(geometric_median),
    "centered_clip": rule(centered_clip),
    "secagg": critic_transform(secure_mean),
    "clipped_secagg": reference_transform(clipped_secure_mean),
    "norm_bounded": chain(norm_bound(), rule(mean_over_agents)),
}


def check_learners(name: str, learners: int) -> None:
    """Raise ValueError, naming the rule, if the aggregator ``name`` cannot combine ``learners`` critics (Krum and
    the trimmed mean need several): checked on a one-parameter stand-in, before any training is traced."""
    transform = AGGREGATORS[name]
    stand_in = ({"stand_in": jnp.zeros((learners, 1))},)
    try:
        transform.update(stand_in, transform.init(stand_in), jax.random.key(0))
    except ValueError as error:
        raise ValueError(f"aggregator {name!r}: {error}") from None


class AggregationSettings(Protocol):
    """The fields of a training config that choose its aggregation (``jaxmg.rl.trainer.TrainConfig``'s)."""

    @property
    def aggregator(self) -> str: ...
    @property
    def poisoning(self) -> str: ...
    @property
    def poisoned_owner(self) -> int: ...
    @property
    def dp_clip_norm(self) -> float: ...
    @property
    def dp_noise_multiplier(self) -> float: ...


def aggregation_chain(config: AggregationSettings, first_critics: Callable[[], Critics]) -> CriticTransform:
    """The aggregation of ``config``: the compromised owner's poisoning, then every update clipped and noised for
    differential privacy (in the owners' own code), then the rule.

    Args:
        config: the aggregator, the poisoning and its owner, and the privacy's clip norm and noise multiplier.
        first_critics: the critics a ``stale`` owner sends every round (its initial ones), computed when traced.

    Returns:
        The chain, one transform over the critic and the target critic.
    """
    transforms = []
    if config.poisoning != "none":
        transforms.append(poisoning.poison(config.poisoning, config.poisoned_owner, first_critics))
    if config.dp_clip_norm > 0:
        transforms.append(privacy.clip(config.dp_clip_norm))
        transforms.append(privacy.noise(config.dp_clip_norm, config.dp_noise_multiplier))
    transforms.append(AGGREGATORS[config.aggregator])
    return chain(*transforms)


def round_key(update: jax.Array) -> jax.Array:
    """The PRNG key of the aggregation after ``update``: outside the training's key stream, so that a rule
    that draws changes no other random number (secure aggregation's masks cancel and change none at all)."""
    return jax.random.fold_in(jax.random.key(AGGREGATION_SEED), update)


def is_aggregation_step(update: jax.Array, start: int, every: int) -> jax.Array:
    """Aggregation happens after ``start`` updates and then every ``every`` updates (paper: 100 and 10)."""
    return (update >= start) & ((update - start) % every == 0)


__all__ = [
    "AGGREGATORS",
    "AggregationSettings",
    "aggregation_chain",
    "centered_clip",
    "check_learners",
    "clip_to_median_update",
    "clipped_secure_mean",
    "coordinate_median",
    "geometric_median",
    "is_aggregation_step",
    "krum",
    "mean_over_agents",
    "no_aggregation",
    "norm_bound",
    "round_key",
    "rule",
    "trimmed_mean",
]
