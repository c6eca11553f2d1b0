"""Observation normalisation: a running mean and variance per agent and feature (Chan et al.'s parallel
update), or fixed statistics (``fixed_stats``) that do not follow the data, so that measurement noise is
never magnified by a small observed variance."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

CLIP = 10.0


class RunningStats(struct.PyTreeNode):
    count: jax.Array  # ()
    mean: jax.Array  # (n_agents, obs)
    m2: jax.Array  # sum of squared deviations


def init_stats(shape: tuple[int, ...]) -> RunningStats:
    return RunningStats(count=jnp.zeros(()), mean=jnp.zeros(shape), m2=jnp.zeros(shape))


def fixed_stats(shift: jax.Array, scale: jax.Array) -> RunningStats:
    """Statistics that normalise ``obs`` to ``(obs - shift) / scale`` (to within ``eps``); not to be updated."""
    return RunningStats(count=jnp.ones(()), mean=jnp.asarray(shift), m2=jnp.asarray(scale) ** 2)


def update_stats(stats: RunningStats, batch: jax.Array) -> RunningStats:
    """Merge a batch (leading axis) of observations into the statistics."""
    n = jnp.asarray(batch.shape[0], stats.mean.dtype)
    batch_mean = jnp.mean(batch, axis=0)
    batch_m2 = jnp.sum((batch - batch_mean) ** 2, axis=0)
    total = stats.count + n
    delta = batch_mean - stats.mean
    return RunningStats(
        count=total,
        mean=stats.mean + delta * n / total,
        m2=stats.m2 + batch_m2 + delta**2 * stats.count * n / total,
    )


def normalize(stats: RunningStats, obs: jax.Array, eps: float = 1e-8) -> jax.Array:
    variance = stats.m2 / jnp.maximum(stats.count, 1.0)
    return jnp.clip((obs - stats.mean) / jnp.sqrt(variance + eps), -CLIP, CLIP)


__all__ = ["RunningStats", "fixed_stats", "init_stats", "normalize", "update_stats"]
