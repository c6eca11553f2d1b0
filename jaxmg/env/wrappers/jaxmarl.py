"""The environment as a JaxMARL ``MultiAgentEnv`` (JaxMARL 0.2): one agent per microgrid owner.

Agents are named after the case's microgrids (``MG1``, ...). Each observes its own phase voltages (padded to
the largest microgrid's, :mod:`jaxmg.env.environment`) [and its previous action] in a ``Box``, sends one
correction in [-1, 1] (a ``Box`` of shape ``(1,)``) and receives its own reward; ``dones`` holds every agent
and ``"__all__"``, true when the episode terminated or reached its last control step.

JaxMARL's ``reset(key)`` and ``step(key, state, actions)`` take no params. The environment's params are
therefore carried in the state: :meth:`MicrogridMultiAgentEnv.reset` starts from the params given at
construction, :meth:`MicrogridMultiAgentEnv.reset_with_params` from any others, and ``step`` (with its
automatic reset) uses the state's own. So batching over faults, events or attack pools is
``jax.vmap(env.reset_with_params)(keys, batched_params)`` followed by ``jax.vmap(env.step)`` as usual.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from jaxmarl.environments import spaces
from jaxmarl.environments.multi_agent_env import MultiAgentEnv, State

from jaxmg.env.environment import EnvParams, EnvState, MicrogridEnv, make
from jaxmg.env.wrappers import agent_observation_bounds
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE

ALL = "__all__"


@struct.dataclass
class MultiAgentState(State):
    """JaxMARL's state (``done``, ``step``: control steps taken) with the environment's and the params it runs
    under."""

    env: EnvState
    params: EnvParams


class MicrogridMultiAgentEnv(MultiAgentEnv):
    """:class:`~jaxmg.env.environment.MicrogridEnv` behind JaxMARL's interface (module docstring).

    Args:
        env: the environment; with ``params``, or neither (then ``case`` is made).
        params: its params, the ones :meth:`reset` starts from.
        case: the case to make when no environment is given.
    """

    def __init__(
        self, env: MicrogridEnv | None = None, params: EnvParams | None = None, case: str = DEFAULT_ISLANDED_CASE
    ) -> None:
        if (env is None) != (params is None):
            raise ValueError("pass both env and params, or neither")
        if env is None or params is None:
            env, params = make(case)
        super().__init__(num_agents=env.n_agents)
        self.env, self.params = env, params
        self.agents = list(env.microgrid_names)
        low, high = agent_observation_bounds(env)
        self.observation_spaces = {a: spaces.Box(low, high, low.shape) for a in self.agents}
        self.action_spaces = {a: spaces.Box(-1.0, 1.0, (env.action_size,)) for a in self.agents}

    @property
    def name(self) -> str:
        return "jaxmg-microgrids"

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    @partial(jax.jit, static_argnums=(0,))
    def reset(self, key: jax.Array) -> tuple[dict[str, jax.Array], MultiAgentState]:
        return self.reset_with_params(key, self.params)

    def reset_with_params(self, key: jax.Array, params: EnvParams) -> tuple[dict[str, jax.Array], MultiAgentState]:
        """An episode under ``params`` (which ``step`` then keeps using)."""
        obs, state = self.env.reset(key, params)
        done = jnp.zeros((), bool)
        return self._by_agent(obs), MultiAgentState(done=done, step=state.time_step, env=state, params=params)

    @partial(jax.jit, static_argnums=(0,))
    def step(
        self, key: jax.Array, state: MultiAgentState, actions: dict[str, jax.Array], reset_state: Any = None
    ) -> tuple[dict[str, jax.Array], MultiAgentState, dict[str, jax.Array], dict[str, jax.Array], dict[str, Any]]:
        """One control interval; at an episode's end the observations and state are a fresh episode's under the
        same params (or ``reset_state``, if given)."""
        key_step, key_reset = jax.random.split(key)
        obs, next_state, rewards, dones, infos = self.step_env(key_step, state, actions)
        if reset_state is None:
            reset_obs, reset_state = self.reset_with_params(key_reset, state.params)
        else:
            reset_obs = self._by_agent(self.env.observe(reset_state.env, reset_state.params))
        done = dones[ALL]
        next_state = jax.tree_util.tree_map(lambda r, s: jax.lax.select(done, r, s), reset_state, next_state)
        obs = jax.tree_util.tree_map(lambda r, s: jax.lax.select(done, r, s), reset_obs, obs)
        return obs, next_state, rewards, dones, infos

    def step_env(  # type: ignore[override]  # JaxMARL's base types the state as its bare State
        self, key: jax.Array, state: MultiAgentState, actions: dict[str, jax.Array]
    ) -> tuple[dict[str, jax.Array], MultiAgentState, dict[str, jax.Array], dict[str, jax.Array], dict[str, Any]]:
        del key  # the environment's own key stream (in its state) drives its faults
        dtype = state.params.v_steady.dtype
        action = jnp.stack([jnp.reshape(actions[a], ()).astype(dtype) for a in self.agents])
        obs, env_state, reward, terminated, truncated, info = self.env.step_env(state.env, action, state.params)
        done = terminated | truncated
        dones = {a: done for a in self.agents} | {ALL: done}
        rewards = {a: reward[k] for k, a in enumerate(self.agents)}
        next_state = dataclasses.replace(state, done=done, step=env_state.time_step, env=env_state)
        return self._by_agent(obs), next_state, rewards, dones, info

    def get_obs(self, state: MultiAgentState) -> dict[str, jax.Array]:  # type: ignore[override]
        return self._by_agent(self.env.observe(state.env, state.params))

    def _by_agent(self, obs: jax.Array) -> dict[str, jax.Array]:
        return {a: obs[k] for k, a in enumerate(self.agents)}


__all__ = ["MicrogridMultiAgentEnv", "MultiAgentState"]
