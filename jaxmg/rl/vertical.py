"""The vertical critic: every owner embeds its own observation and action, and every critic reads their combination.

Vertical federated learning (the paper's title) joins parties that hold different features of one system. Here
each owner has an encoder of its own (the network of :class:`jaxmg.rl.messages.MessageEncoder`) that maps its
observation and action to an embedding of ``size`` entries in (-1, 1); the owners' embeddings are combined,
sample by sample, by a rule of the aggregation registry (:data:`jaxmg.rl.aggregators.AGGREGATORS`): their mean,
a robust rule, or secure aggregation, whose combination only ever receives pairwise-masked embeddings. Owner
``i``'s critic reads its own observation, the combination and its action, and learns its own reward; the
gradients of every owner's critic loss flow back through the combination into every owner's encoder (the
parties exchange embeddings forward and their gradients backward, as in split learning). No owner sees
another's readings, actions or rewards, only the combination of everyone's embeddings.

The actors act on their owner's observation alone (they do not read the combination), so a trained policy
runs where each owner is, without any exchange. Two approximations keep one gradient step one pass: the
combination at the next observation uses the actions the owners' current actors sample there and the current
encoders, without gradient (as a target); in an actor's loss the combination keeps the batch's actions, and
the owner's new action enters its critic directly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxmg.rl.aggregators import AGGREGATORS

# The registry's rules that combine embeddings: those without state (a rule that clips updates against the last
# aggregate has no meaning for embeddings, which are new every sample).
VERTICAL_RULES = ("mean", "median", "trimmed", "geometric_median", "centered_clip", "secagg")


def combine(rule: str, embeddings: jax.Array, key: jax.Array) -> jax.Array:
    """The owners' embeddings combined by ``rule``, sample by sample.

    Args:
      rule: a name of :data:`VERTICAL_RULES`.
      embeddings: (..., n_owners, size) every owner's embedding.
      key: the combination's key (secure aggregation's masks: each sample its own).
    Returns:
      (..., size). Secure aggregation's quantised sum has no gradient of its own: its gradient is the mean's,
      which it equals to within the quantisation (straight through).
    """
    if rule not in VERTICAL_RULES:
        raise ValueError(f"vertical rule {rule!r}: not one of {VERTICAL_RULES}")
    transform = AGGREGATORS[rule]
    samples = embeddings.reshape(-1, *embeddings.shape[-2:])

    def one(owners: jax.Array, sample_key: jax.Array) -> jax.Array:
        critics = ({"embedding": owners},)
        combined, _ = transform.update(critics, transform.init(critics), sample_key)
        return combined[0]["embedding"][0]

    combined = jax.vmap(one)(samples, jax.random.split(key, samples.shape[0]))
    if rule == "secagg":
        mean = jnp.mean(samples, axis=-2)
        combined = mean + jax.lax.stop_gradient(combined - mean)
    return combined.reshape(*embeddings.shape[:-2], embeddings.shape[-1])


__all__ = ["VERTICAL_RULES", "combine"]
