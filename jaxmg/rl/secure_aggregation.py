"""Secure aggregation of the owners' critics by pairwise additive masks (Bonawitz et al. 2017), in process.

Every pair of owners (i < j) derives, each round, the same mask from the seed it shares; owner i adds it to
its critic, owner j subtracts it, and the masks cancel in the sum: the aggregator only ever receives masked
critics and learns nothing but their sum. The arithmetic is on integers modulo 2^32, the critics quantised to
fixed point with :data:`FRACTION_BITS` fractional bits, so that each masked critic is uniformly distributed
whatever the critic (a one-time pad) and the sum is exact up to the quantisation: the mean is within
2^-(FRACTION_BITS + 1) of the float mean in every coordinate, and does not depend on the masks at all.

What this does not do: the owners' pairwise seeds would come from a key agreement (Diffie-Hellman) and the
dropout recovery of SecAgg+ from secret sharing; here one process plays every owner, so ``key`` stands for the
seeds they agreed. Flower's SecAgg+ (the federated deployment) does the rest. A robust rule needs the individual
critics that masking hides: a masked sum can only be a mean.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

FRACTION_BITS = 16
# Fixed point in int32: a quantised value, and a sum of owners' values, must stay below 2^(31 - FRACTION_BITS).
LARGEST_VALUE = 2.0 ** (31 - FRACTION_BITS)


def quantise(values: jax.Array) -> jax.Array:
    """Float values (each |v| < :data:`LARGEST_VALUE`) as fixed-point integers modulo 2^32."""
    fixed = jnp.round(values * 2.0**FRACTION_BITS).astype(jnp.int32)
    return jax.lax.bitcast_convert_type(fixed, jnp.uint32)


def dequantise(fixed: jax.Array) -> jax.Array:
    """The float32 values of fixed-point integers modulo 2^32 (read as signed)."""
    return jax.lax.bitcast_convert_type(fixed, jnp.int32).astype(jnp.float32) / 2.0**FRACTION_BITS


def owner_mask(owner: int, pair_keys: dict[int, jax.Array], size: int) -> jax.Array:
    """(size,) uint32: owner ``owner``'s total mask from the keys it shares with each other owner j
    (``pair_keys[j]``): +m_ij for j > i and -m_ji for j < i, each m the pair's own stream, so that the owners'
    masks sum to 0 modulo 2^32. The owners in separate processes (``train.federated``) call it with the keys
    of their key agreement."""
    total = jnp.zeros(size, jnp.uint32)
    for other, pair_key in sorted(pair_keys.items()):
        mask = jax.random.bits(pair_key, (size,), jnp.uint32)
        total = total + mask if owner < other else total - mask
    return total


def pair_masks(key: jax.Array, owners: int, size: int) -> jax.Array:
    """(owners, size) uint32: every owner's :func:`owner_mask`, the pairs' keys drawn from ``key`` (one process
    plays every owner); the rows sum to 0 modulo 2^32."""

    def pair_key(i: int, j: int) -> jax.Array:
        return jax.random.fold_in(jax.random.fold_in(key, min(i, j)), max(i, j))

    return jnp.stack([owner_mask(i, {j: pair_key(i, j) for j in range(owners) if j != i}, size) for i in range(owners)])


def masked_critics(stacked: Any, key: jax.Array) -> jax.Array:
    """(owners, parameters) uint32: what each owner sends, its quantised critic plus its pairwise masks."""
    rows = jax.vmap(lambda agent: ravel_pytree(agent)[0])(stacked)
    return quantise(rows) + pair_masks(key, rows.shape[0], rows.shape[1])


def unmasked_mean(masked: jax.Array) -> jax.Array:
    """(parameters,) float32: the mean of the owners' critics from their masked vectors alone."""
    return dequantise(jnp.sum(masked, axis=0, dtype=jnp.uint32)) / masked.shape[0]


def secure_mean(stacked: Any, key: jax.Array) -> Any:
    """The owners' mean critic through masked vectors only, given back to every owner (the ``secagg`` rule)."""
    _, unravel = ravel_pytree(jax.tree_util.tree_map(lambda x: x[0], stacked))
    mean = unravel(unmasked_mean(masked_critics(stacked, key)))
    return jax.tree_util.tree_map(lambda m, x: jnp.broadcast_to(m, x.shape).astype(x.dtype), mean, stacked)


__all__ = [
    "FRACTION_BITS",
    "LARGEST_VALUE",
    "dequantise",
    "masked_critics",
    "owner_mask",
    "pair_masks",
    "quantise",
    "secure_mean",
    "unmasked_mean",
]
