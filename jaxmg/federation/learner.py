"""One owner's learning: the per-learner half of ``jaxmg.rl.trainer.Trainer.iterate``, in the owner's process.

The owner holds its own actor, critics, replay buffer, observation statistics and PRNG key, nothing else: the
grid process steps the environments and the Flower server aggregates the critics. The arithmetic is the
trainer's (the same SAC update, sampling, normalisation, exploration and clipped double-Q schedule), so a
federated run is the in-process run's distribution; not its bits, since each process draws from its own key
(``jax.random.fold_in(key(seed), owner)``).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.flatten_util import ravel_pytree

from jaxmg.env.environment import EnvParams
from jaxmg.rl.normalization import RunningStats, normalize, update_stats
from jaxmg.rl.replay import ReplayBuffer, Transition, add, init_buffer, sample
from jaxmg.rl.sac import AgentState
from jaxmg.rl.trainer import Trainer


class OwnerState(struct.PyTreeNode):
    agent: AgentState
    buffer: ReplayBuffer
    stats: RunningStats
    key: jax.Array
    iteration: jax.Array  # int32: grid iterations this owner has acted in
    updates: jax.Array  # int32


class OwnerLearner:
    """The jitted local steps of owner ``owner`` of ``trainer`` (a per-agent trainer)."""

    def __init__(self, trainer: Trainer, owner: int) -> None:
        if trainer.centralized:
            raise ValueError("a federated owner needs per-agent learners")
        self.trainer, self.owner, self.sac, self.config = trainer, owner, trainer.sac, trainer.config
        self.act = jax.jit(self._act)
        self.store = jax.jit(self._store, donate_argnums=0)
        self.update = jax.jit(self._update, donate_argnums=0)

    def init(self, seed: int, params: EnvParams) -> OwnerState:
        env, config = self.trainer.env, self.config
        key = jax.random.fold_in(jax.random.key(seed), self.owner)
        agent_key, key = jax.random.split(key)
        obs = jnp.zeros(env.observation_size)
        example = Transition(
            obs=obs, action=jnp.zeros(self.sac.action_size), reward=jnp.zeros(()), next_obs=obs, done=jnp.zeros(())
        )
        capacity = min(config.buffer_size, max(config.total_env_steps, config.n_envs))
        stats = self.trainer.initial_stats((env.n_agents, env.observation_size), params)
        own_stats = RunningStats(count=stats.count, mean=stats.mean[self.owner], m2=stats.m2[self.owner])
        return OwnerState(
            agent=self.sac.init(agent_key),
            buffer=init_buffer(capacity, example),
            stats=own_stats,
            key=key,
            iteration=jnp.int32(0),
            updates=jnp.int32(0),
        )

    def exploring(self, state: OwnerState) -> bool:
        return int(state.iteration) * self.config.n_envs < self.config.random_env_steps

    def _act(self, state: OwnerState, obs: jax.Array) -> tuple[jax.Array, OwnerState]:
        """(n_envs, action) actions for the owner's observations, and the state with its key moved on."""
        key, action_key, random_key = jax.random.split(state.key, 3)
        policy = self.sac.act(state.agent, normalize(state.stats, obs), action_key)
        uniform = jax.random.uniform(random_key, policy.shape, minval=-1.0, maxval=1.0)
        exploring = state.iteration * self.config.n_envs < self.config.random_env_steps
        return jnp.where(exploring, uniform, policy), state.replace(key=key)

    def _store(self, state: OwnerState, transition: Transition) -> OwnerState:
        buffer = add(state.buffer, transition)
        stats = (
            update_stats(state.stats, transition.next_obs)
            if self.config.observation_scaling == "running"
            else state.stats
        )
        return state.replace(buffer=buffer, stats=stats, iteration=state.iteration + 1)

    def _update(self, state: OwnerState) -> OwnerState:
        config = self.config
        key, sample_key, step_key = jax.random.split(state.key, 3)
        batch = sample(state.buffer, sample_key, config.sac.batch_size)
        batch = batch.replace(obs=normalize(state.stats, batch.obs), next_obs=normalize(state.stats, batch.next_obs))
        twin = state.updates < config.twin_fraction * config.total_updates
        agent, _ = self.sac.update(state.agent, batch, step_key, twin)
        return state.replace(agent=agent, key=key, updates=state.updates + 1)

    # --- what the owner sends to the aggregation and takes back ---

    @staticmethod
    def critic_vectors(state: OwnerState) -> list[np.ndarray]:
        """The owner's critic and target critic, each as one float32 vector."""
        return [
            np.asarray(ravel_pytree(tree)[0], np.float32) for tree in (state.agent.critic, state.agent.target_critic)
        ]

    @staticmethod
    def with_critics(state: OwnerState, vectors: list[np.ndarray]) -> OwnerState:
        """The state with its critic and target critic replaced by the aggregate's ``vectors``."""
        trees: list[Any] = []
        for tree, vector in zip((state.agent.critic, state.agent.target_critic), vectors, strict=True):
            flat, unravel = ravel_pytree(tree)
            if vector.shape != flat.shape:
                raise ValueError(f"an aggregate of {vector.shape[0]} values for a critic of {flat.shape[0]}")
            trees.append(unravel(jnp.asarray(vector, flat.dtype)))
        return state.replace(agent=state.agent.replace(critic=trees[0], target_critic=trees[1]))


__all__ = ["OwnerLearner", "OwnerState"]
