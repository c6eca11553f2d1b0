"""The collect + update loop of SAC, decentralized SAC and FedSAC, ``jit``-compiled end to end.

One *iteration* steps all ``n_envs`` environments once (one env-step each), writes the transitions to the
replay buffer, and takes ``updates_per_iteration`` gradient steps of every agent (``vmap`` over the agent
axis). The update-to-data ratio is therefore ``updates_per_iteration / n_envs`` gradient steps per
env-step: with many environments the loop is bound by gradient steps (~200 per second for three agents on
two CPU cores), so a few updates per iteration keep both the physics and the learners busy.

Two independent choices make a method. ``learners``: ``per_agent`` (one learner per microgrid, on its own
observations, action and reward) or ``central`` (one learner, all observations, all actions, the global
reward: the privacy-violating upper reference). ``aggregator``: how the per-agent critics and target
critics are combined after ``fed_start`` updates and every ``fed_every`` updates, by name from
``jaxmg.rl.aggregators.AGGREGATORS``. Clipped double-Q is used for the first ``twin_fraction`` of the
updates and one critic afterwards. ``MODES`` names the paper's three methods as such choices.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxmg.env.environment import EnvParams, EnvState, MicrogridEnv
from jaxmg.errors import RunError
from jaxmg.rl.aggregators import AGGREGATORS, aggregate_critics, is_aggregation_step
from jaxmg.rl.normalization import RunningStats, init_stats, normalize, update_stats
from jaxmg.rl.replay import ReplayBuffer, Transition, add, init_buffer, sample
from jaxmg.rl.sac import SAC, AgentState, SACConfig

LEARNERS = ("per_agent", "central")
# The paper's methods. Decentralized and centralized SAC are plain SAC: clipped double-Q throughout.
MODES: dict[str, dict[str, Any]] = {
    "fed": {"learners": "per_agent", "aggregator": "mean", "twin_fraction": 0.5},
    "decentralized": {"learners": "per_agent", "aggregator": "none", "twin_fraction": 1.0},
    "centralized": {"learners": "central", "aggregator": "none", "twin_fraction": 1.0},
}


class SolveFailureError(RunError):
    """Too many of the environment's solves did not converge for the training to mean anything."""


@dataclass(frozen=True)
class TrainConfig:
    learners: str = "per_agent"
    aggregator: str = "mean"
    n_envs: int = 256
    total_env_steps: int = 1_000_000
    updates_per_iteration: int = 4
    random_env_steps: int = 10_240  # uniform random actions until this many env-steps are collected
    buffer_size: int = 1_000_000
    fed_start: int = 100
    fed_every: int = 10
    twin_fraction: float = 0.5  # clipped double-Q for this fraction of the updates, one critic afterwards
    max_nonconverged_fraction: float = 0.01  # of the solves of a logged chunk, before training stops
    sac: SACConfig = field(default_factory=SACConfig)

    def __post_init__(self):
        if self.learners not in LEARNERS:
            raise ValueError(f"learners must be one of {LEARNERS}, got {self.learners!r}")
        if self.aggregator not in AGGREGATORS:
            raise ValueError(f"aggregator must be one of {tuple(AGGREGATORS)}, got {self.aggregator!r}")
        for name in ("n_envs", "updates_per_iteration", "buffer_size", "fed_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("random_env_steps", "fed_start"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must not be negative, got {getattr(self, name)}")
        for name in ("twin_fraction", "max_nonconverged_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.total_env_steps < self.n_envs:
            raise ValueError(f"total_env_steps {self.total_env_steps} is less than one step of n_envs {self.n_envs}")

    @property
    def iterations(self) -> int:
        return self.total_env_steps // self.n_envs

    @property
    def total_updates(self) -> int:
        return self.iterations * self.updates_per_iteration


@struct.dataclass
class TrainState:
    agents: AgentState  # stacked on a leading learner axis
    buffer: ReplayBuffer
    stats: RunningStats
    env_state: EnvState  # batched over n_envs
    obs: jax.Array  # (n_envs, n_env_agents, obs)
    key: jax.Array
    iteration: jax.Array  # int32
    updates: jax.Array  # int32
    episode_return: jax.Array  # (n_envs, n_learners) return of the running episodes


@struct.dataclass
class IterationMetrics:
    finished_return: jax.Array  # (n_learners,) sum of the returns of the episodes that ended
    finished_episodes: jax.Array  # () how many episodes ended
    critic_loss: jax.Array  # (n_learners,)
    actor_loss: jax.Array
    alpha: jax.Array
    entropy: jax.Array
    nonconverged: jax.Array  # () how many environment steps ended in a solve that did not converge


def nonconverged_share(metrics: IterationMetrics, n_envs: int) -> float:
    """The share of the solves of a chunk of iterations (``metrics`` stacked over them) that failed."""
    failed = np.asarray(metrics.nonconverged)
    return float(failed.sum()) / (failed.size * n_envs)


def check_solves(share: float, config: TrainConfig, iteration: int) -> None:
    """Raise ``SolveFailureError`` when a chunk's share of failed solves is past the config's threshold.

    A failed solve ends its episode with the last good voltages, so a few are harmless; many mean the
    agents learn from a grid that the model no longer describes.
    """
    if share > config.max_nonconverged_fraction:
        raise SolveFailureError(
            f"iteration {iteration}: {share:.2%} of the solves did not converge in the last chunk, more than "
            f"max_nonconverged_fraction {config.max_nonconverged_fraction:.2%}"
        )


@dataclass(frozen=True)
class Trainer:
    env: MicrogridEnv
    config: TrainConfig

    @property
    def centralized(self) -> bool:
        return self.config.learners == "central"

    @property
    def n_learners(self) -> int:
        return 1 if self.centralized else self.env.n_agents

    @property
    def sac(self) -> SAC:
        if self.centralized:
            return SAC(self.config.sac, self.env.n_agents * self.env.observation_size, self.env.n_agents)
        return SAC(self.config.sac, self.env.observation_size, self.env.action_size)

    # --- views between the environment's agents and the learners ---

    def learner_obs(self, obs: jax.Array) -> jax.Array:
        """(..., n_agents, obs) -> (..., n_learners, learner obs)."""
        return obs.reshape(*obs.shape[:-2], 1, -1) if self.centralized else obs

    def env_action(self, action: jax.Array) -> jax.Array:
        """(..., n_learners, learner action) -> (..., n_agents)."""
        return action.reshape(*action.shape[:-2], self.env.n_agents)

    def learner_reward(self, reward: jax.Array) -> jax.Array:
        return jnp.sum(reward, axis=-1, keepdims=True) if self.centralized else reward

    def policy_action(
        self, agents: AgentState, stats: RunningStats, obs: jax.Array, key: jax.Array, deterministic: bool = False
    ) -> jax.Array:
        """Actions (n_envs, n_agents) of every learner for a batch of env observations."""
        learner_obs = normalize(stats, self.learner_obs(obs))
        keys = jax.random.split(key, self.n_learners)
        act = jax.vmap(lambda agent, o, k: self.sac.act(agent, o, k, deterministic), in_axes=(0, 1, 0), out_axes=1)
        return self.env_action(act(agents, learner_obs, keys))

    # --- init and one iteration ---

    def init(self, key: jax.Array, params: EnvParams) -> TrainState:
        config, sac = self.config, self.sac
        agent_key, reset_key, key = jax.random.split(key, 3)
        agents = jax.vmap(sac.init)(jax.random.split(agent_key, self.n_learners))
        obs, env_state = jax.vmap(self.env.reset, in_axes=(0, None))(jax.random.split(reset_key, config.n_envs), params)
        learner = self.learner_obs(obs[0])
        example = Transition(
            obs=learner,
            action=jnp.zeros((self.n_learners, sac.action_size)),
            reward=jnp.zeros(self.n_learners),
            next_obs=learner,
            done=jnp.zeros(self.n_learners),
        )
        capacity = min(config.buffer_size, max(config.total_env_steps, config.n_envs))
        state = TrainState(
            agents=agents,
            buffer=init_buffer(capacity, example),
            stats=init_stats(learner.shape),
            env_state=env_state,
            obs=obs,
            key=key,
            iteration=jnp.int32(0),
            updates=jnp.int32(0),
            episode_return=jnp.zeros((config.n_envs, self.n_learners)),
        )
        # Distinct buffers for every leaf (a target starts as its critic), so the state can be donated.
        return jax.tree_util.tree_map(jnp.copy, state)

    def iterate(self, state: TrainState, params: EnvParams) -> tuple[TrainState, IterationMetrics]:
        config, env = self.config, self.env
        key, action_key, random_key, reset_key, update_key = jax.random.split(state.key, 5)
        policy = self.policy_action(state.agents, state.stats, state.obs, action_key)
        uniform = jax.random.uniform(random_key, policy.shape, minval=-1.0, maxval=1.0)
        exploring = state.iteration * config.n_envs < config.random_env_steps
        action = jnp.where(exploring, uniform, policy)

        next_obs, env_state, reward, terminated, truncated, info = jax.vmap(env.step_env, in_axes=(0, 0, None))(
            state.env_state, action, params
        )
        done = terminated | truncated
        reset_obs, reset_state = jax.vmap(env.reset, in_axes=(0, None))(
            jax.random.split(reset_key, config.n_envs), params
        )

        def select(reset, kept):
            mask = done.reshape(done.shape + (1,) * (kept.ndim - 1))
            return jnp.where(mask, reset, kept)

        learner_reward = self.learner_reward(reward)
        n_learners = self.n_learners
        transition = Transition(
            obs=self.learner_obs(state.obs),
            action=action.reshape(config.n_envs, n_learners, -1),
            reward=learner_reward,
            next_obs=self.learner_obs(next_obs),
            done=jnp.broadcast_to(terminated[:, None], (config.n_envs, n_learners)).astype(jnp.float32),
        )
        buffer = add(state.buffer, transition)
        stats = update_stats(state.stats, transition.next_obs)
        episode_return = state.episode_return + learner_reward
        finished = done.astype(jnp.float32)[:, None]

        def update(carry, key):
            agents, updates = carry
            sample_key, step_key = jax.random.split(key)
            batch = sample(buffer, sample_key, config.sac.batch_size)
            batch = batch.replace(obs=normalize(stats, batch.obs), next_obs=normalize(stats, batch.next_obs))
            twin = updates < config.twin_fraction * config.total_updates
            keys = jax.random.split(step_key, n_learners)
            agents, metrics = jax.vmap(self.sac.update, in_axes=(0, 1, 0, None))(agents, batch, keys, twin)
            aggregated = aggregate_critics(agents, AGGREGATORS[config.aggregator])
            aggregate = is_aggregation_step(updates + 1, config.fed_start, config.fed_every)
            agents = jax.tree_util.tree_map(lambda a, b: jnp.where(aggregate, a, b), aggregated, agents)
            return (agents, updates + 1), metrics

        learning = ~exploring
        (agents, updates), metrics = jax.lax.scan(
            update, (state.agents, state.updates), jax.random.split(update_key, config.updates_per_iteration)
        )
        agents = jax.tree_util.tree_map(lambda new, old: jnp.where(learning, new, old), agents, state.agents)
        updates = jnp.where(learning, updates, state.updates)
        new_state = TrainState(
            agents=agents,
            buffer=buffer,
            stats=stats,
            env_state=jax.tree_util.tree_map(select, reset_state, env_state),
            obs=select(reset_obs, next_obs),
            key=key,
            iteration=state.iteration + 1,
            updates=updates,
            episode_return=episode_return * (1.0 - finished),
        )
        last = jax.tree_util.tree_map(lambda m: m[-1], metrics)
        return new_state, IterationMetrics(
            finished_return=jnp.sum(episode_return * finished, axis=0),
            finished_episodes=jnp.sum(finished),
            critic_loss=last["critic_loss"],
            actor_loss=last["actor_loss"],
            alpha=last["alpha"],
            entropy=last["entropy"],
            nonconverged=jnp.sum(~info["converged"]),
        )

    def run(self, state: TrainState, params: EnvParams, iterations: int) -> tuple[TrainState, IterationMetrics]:
        """``iterations`` iterations inside one ``lax.scan`` (jit this with ``iterations`` static)."""
        return jax.lax.scan(lambda s, _: self.iterate(s, params), state, None, length=iterations)


__all__ = [
    "LEARNERS",
    "MODES",
    "IterationMetrics",
    "SolveFailureError",
    "TrainConfig",
    "TrainState",
    "Trainer",
    "check_solves",
    "nonconverged_share",
]
