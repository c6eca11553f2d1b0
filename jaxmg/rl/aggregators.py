"""Federated aggregation over the leading agent axis of a stacked pytree (FedSAC, paper Algorithm 2).

Only critics are shared: ``fedsac_round`` replaces every agent's critic and target critic by their mean
over agents and leaves actors, temperatures and optimizer states private.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from jaxmg.rl.sac import AgentState


def mean_over_agents(tree: Any) -> Any:
    """Every leaf replaced by its mean over axis 0, broadcast back to all agents."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.mean(x, axis=0), x.shape), tree)


def fedsac_round(agents: AgentState) -> AgentState:
    return agents.replace(critic=mean_over_agents(agents.critic), target_critic=mean_over_agents(agents.target_critic))


def is_aggregation_step(update: jax.Array, start: int, every: int) -> jax.Array:
    """Averaging happens after ``start`` updates and then every ``every`` updates (paper: 100 and 10)."""
    return (update >= start) & ((update - start) % every == 0)


__all__ = ["fedsac_round", "is_aggregation_step", "mean_over_agents"]
