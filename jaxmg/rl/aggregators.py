"""Aggregation of the learners' critics over the leading agent axis (FedSAC, paper Algorithm 2).

An aggregator is a pure function ``fn(stacked) -> stacked`` of a pytree whose every leaf has a leading agent
axis, returning a pytree of the same structure and shapes (each agent's row is what that agent keeps). Only
critics are shared: ``aggregate_critics`` applies one to every agent's critic and target critic and leaves
actors, temperatures and optimizer states private. A new rule (median, trimmed mean, Krum...) is one entry
of ``AGGREGATORS``; one with hyperparameters registers a ``functools.partial`` of them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from jaxmg.rl.sac import AgentState

Aggregator = Callable[[Any], Any]


def no_aggregation(stacked: Any) -> Any:
    """Every agent keeps its own parameters (decentralized learning)."""
    return stacked


def mean_over_agents(stacked: Any) -> Any:
    """Every leaf replaced by its mean over axis 0, broadcast back to all agents."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.mean(x, axis=0), x.shape), stacked)


AGGREGATORS: dict[str, Aggregator] = {"none": no_aggregation, "mean": mean_over_agents}


def aggregate_critics(agents: AgentState, aggregator: Aggregator) -> AgentState:
    return agents.replace(critic=aggregator(agents.critic), target_critic=aggregator(agents.target_critic))


def fedsac_round(agents: AgentState) -> AgentState:
    """FedSAC's round: critics and target critics averaged over agents."""
    return aggregate_critics(agents, mean_over_agents)


def is_aggregation_step(update: jax.Array, start: int, every: int) -> jax.Array:
    """Aggregation happens after ``start`` updates and then every ``every`` updates (paper: 100 and 10)."""
    return (update >= start) & ((update - start) % every == 0)


__all__ = [
    "AGGREGATORS",
    "Aggregator",
    "aggregate_critics",
    "fedsac_round",
    "is_aggregation_step",
    "mean_over_agents",
    "no_aggregation",
]
