"""A replay buffer that lives in JAX arrays (a ring buffer inside the train state), so collect + update jit."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
from flax import struct


class Transition(struct.PyTreeNode):
    """One step of every agent: leading axes (..., n_agents, ...)."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    done: jax.Array  # 1.0 where the next state is terminal (no bootstrap); time limits are not terminal


class ReplayBuffer(struct.PyTreeNode):
    data: Transition  # every leaf has a leading capacity axis
    position: jax.Array  # int32: where the next transition goes
    size: jax.Array  # int32: how many slots are filled

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[0]


def init_buffer(capacity: int, example: Transition) -> ReplayBuffer:
    """An empty buffer for transitions shaped like ``example`` (one transition, no batch axis)."""
    data = jax.tree_util.tree_map(lambda x: jnp.zeros((capacity, *x.shape), x.dtype), example)
    return ReplayBuffer(data=data, position=jnp.int32(0), size=jnp.int32(0))


def add(buffer: ReplayBuffer, batch: Transition) -> ReplayBuffer:
    """Write a batch of transitions (leading axis n <= capacity), overwriting the oldest when full."""
    n = batch.reward.shape[0]
    chex.assert_equal(jax.tree_util.tree_leaves(batch)[0].shape[0], n)
    if n > buffer.capacity:
        raise ValueError(f"a batch of {n} transitions does not fit a buffer of {buffer.capacity}")
    index = (buffer.position + jnp.arange(n)) % buffer.capacity
    data = jax.tree_util.tree_map(lambda store, new: store.at[index].set(new), buffer.data, batch)
    return ReplayBuffer(
        data=data,
        position=(buffer.position + n) % buffer.capacity,
        size=jnp.minimum(buffer.size + n, buffer.capacity),
    )


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> Transition:
    """``batch_size`` transitions drawn uniformly, with replacement, from the filled part."""
    index = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree_util.tree_map(lambda store: store[index], buffer.data)


__all__ = ["ReplayBuffer", "Transition", "add", "init_buffer", "sample"]
