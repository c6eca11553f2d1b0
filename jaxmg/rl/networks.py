"""The paper's networks: 2 hidden layers of 64 ReLU units for the actor and for each critic.

The actor has a second, optional form (:class:`Actor` with ``monotone_mask``): its mean cannot rise with any
masked input (the voltage readings). An owner whose correction only falls as any reading rises settles, under
false data of at most +-b on every reading, where it would settle with every reading shifted by some value in
[-b, b] when its buses move together: the false data can carry it no further than b. An unconstrained network
may weigh one reading against another (a GFM bus against its GFLs), and false data of +-b on readings it weighs
with opposite signs moves where it settles by a multiple of b.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.out)(x)


class MonotoneMLP(nn.Module):
    """An MLP non-decreasing in every input: each weight the softplus of a free parameter (so at least 0), ReLU
    units, and biases spread over the inputs' range so that the units' kinks cover it from the start."""

    hidden: Sequence[int]
    out: int
    bias_spread: float = 3.0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        widths = [*self.hidden, self.out]
        for k, width in enumerate(widths):
            fan_in = x.shape[-1]
            # softplus(raw) starts near 1 / fan_in: each unit starts as a mean of its inputs.
            centre = math.log(math.expm1(1.0 / fan_in))
            raw = self.param(f"raw_kernel_{k}", _normal_around(centre, 0.5), (fan_in, width))
            spread = self.bias_spread if k < len(widths) - 1 else 0.0
            bias = self.param(f"bias_{k}", _uniform_spread(spread), (width,))
            x = x @ jax.nn.softplus(raw) + bias
            if k < len(widths) - 1:
                x = nn.relu(x)
        return x


def _normal_around(centre: float, std: float):
    def init(key: jax.Array, shape: Sequence[int], dtype=jnp.float32) -> jax.Array:
        return centre + std * jax.random.normal(key, shape, dtype)

    return init


def _uniform_spread(spread: float):
    def init(key: jax.Array, shape: Sequence[int], dtype=jnp.float32) -> jax.Array:
        return jax.random.uniform(key, shape, dtype, -spread, spread)

    return init


class Actor(nn.Module):
    """A Gaussian policy before the tanh squashing: (mean, log_std) of each action dimension.

    With ``monotone_mask`` (1 per input the mean must not rise with, 0 per free input) the mean is
    ``F(other inputs) - F(0) - (M(masked inputs) - M(0))``, ``M`` a :class:`MonotoneMLP` and ``F`` an MLP, and
    a separate MLP of every input gives the log-std (which the deployed, deterministic policy does not use)."""

    hidden: Sequence[int]
    action_size: int
    monotone_mask: tuple[float, ...] | None = None

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        if self.monotone_mask is None:
            out = MLP(self.hidden, 2 * self.action_size)(obs)
            mean, log_std = jnp.split(out, 2, axis=-1)
        else:
            mask = jnp.asarray(self.monotone_mask, obs.dtype)
            rising, free = MonotoneMLP(self.hidden, self.action_size), MLP(self.hidden, self.action_size)
            # Both parts are 0 at zero inputs (readings at their set values): an owner whose readings are all at
            # their set values holds its correction, rather than drifting at the networks' offsets. The offsets
            # are one row's, broadcast over the batch.
            zero = jnp.zeros(obs.shape[-1:], obs.dtype)
            mean = free(obs * (1.0 - mask)) - free(zero) - (rising(obs * mask) - rising(zero))
            log_std = MLP(self.hidden, self.action_size)(obs)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class TwinCritic(nn.Module):
    """Two independent Q networks evaluated as one batched computation: returns (2, ...) values."""

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        twin = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=2,
        )
        return twin(self.hidden, 1)(jnp.concatenate([obs, action], axis=-1))[..., 0]


def sample_action(mean: jax.Array, log_std: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A tanh-squashed Gaussian sample in (-1, 1) and its log-probability (summed over action dims)."""
    std = jnp.exp(log_std)
    u = mean + std * jax.random.normal(key, mean.shape, mean.dtype)
    log_normal = -0.5 * (((u - mean) / std) ** 2 + 2.0 * log_std + jnp.log(2.0 * jnp.pi))
    # log |d tanh(u)/du| = 2 (log 2 - u - softplus(-2u)), the numerically stable form.
    log_jacobian = 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return jnp.tanh(u), jnp.sum(log_normal - log_jacobian, axis=-1)


__all__ = ["MLP", "Actor", "MonotoneMLP", "TwinCritic", "sample_action"]
