"""A compromised owner: what one owner sends to the aggregation in place of its critic.

The threat model is the federated-learning one: the compromised owner runs its grid controller as trained (it
learns from the aggregated critic like everyone), but every critic it sends to the aggregation is poisoned,
and the attacker knows what the honest owners send (the omniscient model of the Byzantine-robustness
literature). Every owner receives the aggregate, the compromised one included. A poisoning is a transform
(:func:`poison`, a :class:`jaxmg.rl.aggregation.CriticTransform`) placed before the rule; it changes row ``owner``
of the stacked critics only, and those that read the last aggregate keep it in their state:

- ``sign_flip``: its update (critic minus the last aggregate) reversed and scaled by :data:`SIGN_FLIP_SCALE`
  (the scaled sign-flip of Li et al. 2019; flipping the parameters themselves would only make the mean grow
  geometrically, round after round, until it overflows);
- ``gaussian``: its critic plus Gaussian noise of :data:`GAUSSIAN_SCALE` times its parameters' RMS;
- ``stale``: the critics it was initialised with, every round (an owner that stopped training and replays its
  first message); :data:`STALE_SEED` draws them, as :func:`stale_critics`;
- ``normalized``: after Fang et al. (WWW 2025), the update (critic minus the last aggregate) that points
  against the honest owners' mean update, with the honest updates' median length. It keeps the norm of an
  honest update, so a rule that filters long or distant updates lets it through, and it turns the aggregate's
  update away from the honest direction. Fang et al. search the update's length; this fixes it at the honest
  median, the largest that stays inside the honest owners' spread.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from jaxmg.rl.aggregation import POISONING_STREAM, Critics, CriticTransform, critic_transform, reference_transform

SIGN_FLIP_SCALE = 10.0
GAUSSIAN_SCALE = 1.0  # the noise's standard deviation, in units of the poisoned critic's parameters' RMS
STALE_SEED = 11  # the stale owner's first critic: SAC's initialisation from this key
NORM_FLOOR = 1e-12  # a mean honest update shorter than this has no direction to turn against


def _replace_row(sent: Any, owner: int, row: Any) -> Any:
    return jax.tree_util.tree_map(lambda x, r: x.at[owner].set(r.astype(x.dtype)), sent, row)


def _row(sent: Any, owner: int) -> Any:
    return jax.tree_util.tree_map(lambda x: x[owner], sent)


def sign_flip(sent: Any, reference: Any, owner: int) -> Any:
    """Row ``owner``: the last aggregate minus SIGN_FLIP_SCALE times the row's update from it."""
    flipped = jax.tree_util.tree_map(lambda x, r: r - SIGN_FLIP_SCALE * (x - r), _row(sent, owner), reference)
    return _replace_row(sent, owner, flipped)


def gaussian(sent: Any, owner: int, key: jax.Array) -> Any:
    """Row ``owner`` plus N(0, (GAUSSIAN_SCALE * RMS of the row)^2) in every parameter."""
    vector, unravel = ravel_pytree(_row(sent, owner))
    scale = GAUSSIAN_SCALE * jnp.sqrt(jnp.mean(vector**2))
    return _replace_row(sent, owner, unravel(vector + scale * jax.random.normal(key, vector.shape, vector.dtype)))


def normalized(sent: Any, reference: Any, owner: int) -> Any:
    """Row ``owner``: the last aggregate plus the honest updates' median length against their mean direction."""
    rows = jax.vmap(lambda agent: ravel_pytree(agent)[0])(sent)
    centre, unravel = ravel_pytree(reference)
    updates = rows - centre
    honest = jnp.arange(rows.shape[0]) != owner
    honest_mean = jnp.sum(jnp.where(honest[:, None], updates, 0.0), axis=0) / jnp.sum(honest)
    lengths = jnp.linalg.norm(updates, axis=1)
    # The median of the honest lengths: the owner's own length moved past every other, then the middle ones.
    honest_lengths = jnp.sort(jnp.where(honest, lengths, jnp.inf))[: rows.shape[0] - 1]
    length = jnp.median(honest_lengths)
    direction = honest_mean / jnp.maximum(jnp.linalg.norm(honest_mean), NORM_FLOOR)
    return _replace_row(sent, owner, unravel(centre - length * direction))


def stale_critics(init: Callable[[jax.Array], Any]) -> Critics:
    """The stale owner's message: the critic and target critic of ``init`` (SAC's ``init``) from STALE_SEED."""
    agent = init(jax.random.key(STALE_SEED))
    return agent.critic, agent.target_critic


def stale(owner: int, message: Callable[[], Critics]) -> CriticTransform:
    """Row ``owner`` of every critic replaced by its row of ``message()`` (computed when the update is traced)."""

    def update(critics: Critics, state: tuple, key: jax.Array) -> tuple[Critics, tuple]:
        replaced = tuple(_replace_row(c, owner, m) for c, m in zip(critics, message(), strict=True))
        return replaced, state

    return CriticTransform(lambda critics: (), update)


POISONINGS: tuple[str, ...] = ("none", "sign_flip", "gaussian", "stale", "normalized")


def poison(name: str, owner: int, stale_message: Callable[[], Critics] | None = None) -> CriticTransform:
    """The transform of poisoning ``name`` by owner ``owner``.

    Args:
        name: one of POISONINGS other than ``none`` (which a chain leaves out).
        owner: the compromised owner's row.
        stale_message: for ``stale``, the critics the owner replays (:func:`stale_critics` of SAC's ``init``).

    Returns:
        A transform that changes row ``owner`` only, its draws from the poisoning's key stream.
    """
    if name == "sign_flip":
        return reference_transform(lambda sent, reference, key: sign_flip(sent, reference, owner), POISONING_STREAM)
    if name == "normalized":
        return reference_transform(lambda sent, reference, key: normalized(sent, reference, owner), POISONING_STREAM)
    if name == "gaussian":
        return critic_transform(lambda sent, key: gaussian(sent, owner, key), POISONING_STREAM)
    if name == "stale":
        if stale_message is None:
            raise ValueError("poisoning 'stale' needs the critics the owner replays (stale_message)")
        return stale(owner, stale_message)
    raise ValueError(f"poisoning must be one of {POISONINGS[1:]}, got {name!r}")


__all__ = [
    "GAUSSIAN_SCALE",
    "POISONINGS",
    "SIGN_FLIP_SCALE",
    "STALE_SEED",
    "gaussian",
    "normalized",
    "poison",
    "sign_flip",
    "stale",
    "stale_critics",
]
