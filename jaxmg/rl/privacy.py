"""Differential privacy of the shared critics: clipped updates, Gaussian noise, and the (epsilon, delta) spent.

The unit of privacy is an owner (owner-level DP, the federated setting's "user"): two runs are neighbours when
one owner's whole data differ. Every round each owner clips its update (its critic minus the last aggregate)
to ``clip_norm`` and adds Gaussian noise of standard deviation ``noise_multiplier * clip_norm / sqrt(n)``, so
that the sum over the n owners carries noise ``noise_multiplier * clip_norm``: the Gaussian mechanism on a sum
of sensitivity ``clip_norm`` (distributed DP, which composes with secure aggregation: no single noisy update
is needed in the clear). The aggregation must then be a mean (``mean``, ``secagg``), whose sensitivity this
is; a robust rule has another. Each round releases two aggregates (critic and target critic), both counted.
The clipping (:func:`clip`) and the noise (:func:`noise`) are transforms of the aggregation's chain
(:mod:`jaxmg.rl.aggregation`), before the rule.

The accounting is Google's ``dp_accounting`` (Rényi DP of the self-composed Gaussian mechanism, no
subsampling: every owner takes part in every round), not a formula of this project's own.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from jaxmg.rl.aggregation import NOISE_STREAM, CriticTransform, critic_transform, reference_transform

RELEASES_PER_ROUND = 2  # the critic and the target critic
DP_AGGREGATORS = frozenset({"mean", "secagg"})  # the rules whose sensitivity is clip_norm over the owners


def _clip(stacked: Any, reference: Any, clip_norm: float) -> Any:
    rows = jax.vmap(lambda agent: ravel_pytree(agent)[0])(stacked)
    centre, unravel = ravel_pytree(reference)
    updates = rows - centre
    lengths = jnp.linalg.norm(updates, axis=1, keepdims=True)
    clipped = updates * jnp.minimum(1.0, clip_norm / jnp.maximum(lengths, 1e-12))
    return jax.vmap(unravel)(centre + clipped)


def clip(clip_norm: float) -> CriticTransform:
    """Every owner's critic as the last aggregate (kept in the state) plus its update clipped to ``clip_norm``."""
    return reference_transform(lambda stacked, reference, key: _clip(stacked, reference, clip_norm))


def _noise(stacked: Any, key: jax.Array, clip_norm: float, noise_multiplier: float) -> Any:
    rows = jax.vmap(lambda agent: ravel_pytree(agent)[0])(stacked)
    _, unravel = ravel_pytree(jax.tree_util.tree_map(lambda x: x[0], stacked))
    owners = rows.shape[0]
    noise = noise_multiplier * clip_norm / jnp.sqrt(owners) * jax.random.normal(key, rows.shape, rows.dtype)
    return jax.vmap(unravel)(rows + noise)


def noise(clip_norm: float, noise_multiplier: float) -> CriticTransform:
    """Every owner's critic plus its share of the Gaussian noise, drawn from the noise's key stream: the shares
    of all owners add up to ``noise_multiplier * clip_norm`` (a multiplier of 0 adds zeros)."""
    return critic_transform(lambda stacked, key: _noise(stacked, key, clip_norm, noise_multiplier), NOISE_STREAM)


def epsilon(noise_multiplier: float, rounds: int, delta: float) -> float:
    """The epsilon at ``delta`` of ``rounds`` aggregation rounds (each ``RELEASES_PER_ROUND`` Gaussian
    releases of multiplier ``noise_multiplier``), by dp_accounting's RDP accountant; inf without noise."""
    if noise_multiplier <= 0.0:
        return float("inf")
    if rounds <= 0:
        return 0.0
    import dp_accounting
    from dp_accounting import rdp

    accountant = rdp.RdpAccountant()
    event = dp_accounting.GaussianDpEvent(noise_multiplier)
    accountant.compose(dp_accounting.SelfComposedDpEvent(event, RELEASES_PER_ROUND * rounds))
    return float(accountant.get_epsilon(delta))


def aggregation_rounds(total_updates: int, fed_start: int, fed_every: int) -> int:
    """How many aggregations a run of ``total_updates`` makes (``aggregators.is_aggregation_step``'s schedule:
    after update ``fed_start`` and every ``fed_every`` updates after it)."""
    first = fed_start if fed_start >= 1 else fed_every  # update 0 is never one (the count starts at 1)
    return 0 if total_updates < first else (total_updates - first) // fed_every + 1


__all__ = ["DP_AGGREGATORS", "RELEASES_PER_ROUND", "aggregation_rounds", "clip", "epsilon", "noise"]
