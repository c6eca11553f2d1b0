"""Aggregation of the owners' critics as a chain of transforms, in the shape of optax's ``GradientTransformation``.

What flows through a chain is ``critics``: a tuple of pytrees (the trainer's critic and target critic), every
leaf stacked on a leading owner axis; row ``i`` is what owner ``i`` sends and, after the rule, what it keeps.
A :class:`CriticTransform` is three pure functions:

- ``init(critics) -> state``: its state before the first round (``()`` for a transform that keeps nothing);
- ``update(critics, state, key) -> (critics, state)``: one round, ``key`` the round's key
  (``jaxmg.rl.aggregators.round_key``);
- ``record(state, aggregate) -> state``: what it keeps of the round's outcome, the chain's output (every
  owner's aggregate). A transform that works on the owners' updates (a critic minus the last aggregate: a
  poisoning, clipping) acts before the rule that makes the aggregate, so it learns the aggregate only here.

:func:`chain` runs transforms in order, their states a tuple; :func:`aggregation_round` is one round of a
transform, update then record. The helpers :func:`critic_transform` and :func:`reference_transform` lift a
function of one stacked critic to a transform over every critic of the tuple, the second keeping the last
aggregate (initially the owners' mean critic) in its state.

Keys: a transform that draws takes critic ``k``'s key from its own stream ``s``, ``fold_in(key, s * len(critics)
+ k)`` (:func:`stream_key`), so that a transform added to a chain changes no other transform's random numbers.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

Critics = tuple[Any, ...]
RULE_STREAM = 0  # the rule's draws (secure aggregation's masks)
POISONING_STREAM = 1  # a compromised owner's draws
NOISE_STREAM = 2  # differential privacy's noise


def keep_state(state: Any, aggregate: Critics) -> Any:
    """The ``record`` of a transform that keeps nothing of the aggregate: its state unchanged."""
    return state


class CriticTransform(NamedTuple):
    """A step of the aggregation: ``init(critics) -> state``, ``update(critics, state, key) -> (critics, state)``
    and ``record(state, aggregate) -> state`` (the module's docstring)."""

    init: Callable[[Critics], Any]
    update: Callable[[Critics, Any, jax.Array], tuple[Critics, Any]]
    record: Callable[[Any, Critics], Any] = keep_state


def stream_key(key: jax.Array, stream: int, critic: int, critics: int) -> jax.Array:
    """The key of critic ``critic`` (of ``critics``) in stream ``stream`` of the round's ``key``."""
    return jax.random.fold_in(key, stream * critics + critic)


def chain(*transforms: CriticTransform) -> CriticTransform:
    """The transforms applied in order, each to the previous one's output; the state is the tuple of theirs.

    Args:
        transforms: the steps, first to last (a poisoning, clipping and noise, then the rule).

    Returns:
        One transform whose ``record`` passes the aggregate to every step.
    """

    def init(critics: Critics) -> tuple:
        return tuple(transform.init(critics) for transform in transforms)

    def update(critics: Critics, state: tuple, key: jax.Array) -> tuple[Critics, tuple]:
        states = []
        for transform, own in zip(transforms, state, strict=True):
            critics, own = transform.update(critics, own, key)
            states.append(own)
        return critics, tuple(states)

    def record(state: tuple, aggregate: Critics) -> tuple:
        return tuple(transform.record(own, aggregate) for transform, own in zip(transforms, state, strict=True))

    return CriticTransform(init, update, record)


def aggregation_round(transform: CriticTransform, critics: Critics, state: Any, key: jax.Array) -> tuple[Critics, Any]:
    """One round of ``transform``: its update, then what it records of the aggregate that update made.

    Args:
        transform: the aggregation (usually a :func:`chain`).
        critics: the stacked critics the owners hold.
        state: the transform's state (its ``init``, or the last round's).
        key: the round's key.

    Returns:
        The aggregate (every owner's row) and the transform's next state.
    """
    aggregate, state = transform.update(critics, state, key)
    return aggregate, transform.record(state, aggregate)


def critic_transform(fn: Callable[[Any, jax.Array], Any], stream: int = RULE_STREAM) -> CriticTransform:
    """The stateless transform that maps every critic by ``fn(stacked, key)``, critic ``k``'s key from
    ``stream``."""

    def update(critics: Critics, state: tuple, key: jax.Array) -> tuple[Critics, tuple]:
        n = len(critics)
        return tuple(fn(stacked, stream_key(key, stream, k, n)) for k, stacked in enumerate(critics)), state

    return CriticTransform(lambda critics: (), update)


def owners_mean(critics: Critics) -> Critics:
    """Every critic's mean over the owners (no owner axis): the last aggregate before any aggregation."""
    return tuple(jax.tree_util.tree_map(lambda x: jnp.mean(x, axis=0), stacked) for stacked in critics)


def first_owner(critics: Critics) -> Critics:
    """Every critic's first owner's row (no owner axis): after the rule, every owner's aggregate."""
    return tuple(jax.tree_util.tree_map(lambda x: x[0], stacked) for stacked in critics)


def reference_transform(fn: Callable[[Any, Any, jax.Array], Any], stream: int = RULE_STREAM) -> CriticTransform:
    """The transform that maps every critic by ``fn(stacked, last_aggregate, key)``, critic ``k``'s key from
    ``stream``; its state is the last aggregate (one critic each, no owner axis), initially the owners' mean."""

    def update(critics: Critics, state: Critics, key: jax.Array) -> tuple[Critics, Critics]:
        n = len(critics)
        mapped = tuple(
            fn(stacked, reference, stream_key(key, stream, k, n))
            for k, (stacked, reference) in enumerate(zip(critics, state, strict=True))
        )
        return mapped, state

    return CriticTransform(owners_mean, update, lambda state, aggregate: first_owner(aggregate))


__all__ = [
    "NOISE_STREAM",
    "POISONING_STREAM",
    "RULE_STREAM",
    "CriticTransform",
    "Critics",
    "aggregation_round",
    "chain",
    "critic_transform",
    "first_owner",
    "keep_state",
    "owners_mean",
    "reference_transform",
    "stream_key",
]
