"""The environment as a gymnax ``Environment`` (gymnax 1.1), for the JAX RL libraries written against it.

Two views of the same episodes:

* ``view="single"`` (a single learner, e.g. rejax's SAC or PPO): the observation is every agent's,
  flattened agent-major; the action one correction per agent in [-1, 1]; the reward the global one (the sum
  over the owners, paper eq. 6).
* ``view="multi"`` (a multi-agent learner): observations ``(n_agents, observation_size)``, rewards
  ``(n_agents,)``, one action per agent.

Everything an episode depends on stays in the params (:class:`GymnaxParams` holds the environment's
:class:`~jaxmg.env.environment.EnvParams`): the attack pool, the benign events and the meter and link
faults can be batched with ``jax.vmap`` over ``params.env`` (e.g. ``in_axes`` from
:func:`jaxmg.env.environment.faults_in_axes`), exactly as for the environment itself. ``step`` resets
automatically, as gymnax's does; the finished episode's last observation is ``info["final_observation"]``.

Learners written for gymnax 0.0.9's five-value ``step`` (rejax 0.1.3 among them) take
:func:`five_value_step` of this environment: ``done`` is ``terminated | truncated``.
"""

from __future__ import annotations

from functools import partial
from typing import Any, TypeVar

import jax
import jax.numpy as jnp
from flax import struct
from gymnax.environments import environment, spaces

from jaxmg.env.environment import EnvParams, EnvState, MicrogridEnv, make
from jaxmg.env.wrappers import agent_observation_bounds
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE

VIEWS = ("single", "multi")
T = TypeVar("T")


@struct.dataclass
class GymnaxParams(environment.EnvParams):
    """gymnax's params (its ``max_steps_in_episode``: the episode's control steps) around the environment's."""

    env: EnvParams | None = None


@struct.dataclass
class GymnaxState(environment.EnvState):
    """gymnax's state (its ``time``: control steps taken) around the environment's."""

    env: EnvState | None = None


class MicrogridGymnax(environment.Environment[GymnaxState, GymnaxParams]):
    """:class:`~jaxmg.env.environment.MicrogridEnv` behind gymnax's interface (module docstring).

    Args:
        env: the environment; with ``params``, or neither (then ``case`` is made).
        params: its params.
        case: the case to make when no environment is given.
        view: ``"single"`` or ``"multi"``.
    """

    def __init__(
        self,
        env: MicrogridEnv | None = None,
        params: EnvParams | None = None,
        case: str = DEFAULT_ISLANDED_CASE,
        view: str = "single",
    ) -> None:
        if (env is None) != (params is None):
            raise ValueError("pass both env and params, or neither")
        if view not in VIEWS:
            raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
        if env is None or params is None:
            env, params = make(case)
        self.env, self.view = env, view
        self._params = params

    @property
    def default_params(self) -> GymnaxParams:
        return GymnaxParams(max_steps_in_episode=self.env.config.episode_steps, env=self._params)

    @property
    def name(self) -> str:
        return f"jaxmg-microgrids-{self.view}"

    @property
    def num_actions(self) -> int:
        return self.env.n_agents

    def reset_env(self, key: jax.Array, params: GymnaxParams) -> tuple[jax.Array, GymnaxState]:
        obs, state = self.env.reset(key, _inner(params.env))
        return self._observation(obs), GymnaxState(time=state.time_step, env=state)

    def step_env(
        self, key: jax.Array, state: GymnaxState, action: jax.Array, params: GymnaxParams
    ) -> tuple[jax.Array, GymnaxState, jax.Array, jax.Array, dict[str, Any]]:
        del key  # the environment's own key stream (in its state) drives its faults
        env_params = _inner(params.env)
        action = jnp.reshape(action, (self.env.n_agents,)).astype(env_params.v_steady.dtype)
        obs, env_state, reward, terminated, _, info = self.env.step_env(_inner(state.env), action, env_params)
        info = {**info, "agent_rewards": reward}
        reward = jnp.sum(reward) if self.view == "single" else reward
        return self._observation(obs), GymnaxState(time=env_state.time_step, env=env_state), reward, terminated, info

    def is_truncated(self, state: GymnaxState, params: GymnaxParams) -> jax.Array:
        return state.time >= params.max_steps_in_episode

    def _observation(self, obs: jax.Array) -> jax.Array:
        return jnp.reshape(obs, (-1,)) if self.view == "single" else obs

    def observation_space(self, params: GymnaxParams) -> spaces.Box:
        low, high = agent_observation_bounds(self.env)
        n = self.env.n_agents
        if self.view == "single":
            return spaces.Box(jnp.tile(low, n), jnp.tile(high, n), (n * low.shape[0],), jnp.float32)
        return spaces.Box(jnp.tile(low, (n, 1)), jnp.tile(high, (n, 1)), (n, low.shape[0]), jnp.float32)

    def action_space(self, params: GymnaxParams) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, (self.env.n_agents * self.env.action_size,), jnp.float32)


def _inner(value: T | None) -> T:
    """The environment's params or state inside gymnax's (the wrappers' fields default to None)."""
    if value is None:
        raise ValueError("GymnaxParams.env and GymnaxState.env hold the environment's params and state")
    return value


class FiveValueStep:
    """A gymnax environment whose ``step`` returns gymnax 0.0.9's five values ``(obs, state, reward, done,
    info)``, ``done = terminated | truncated``; everything else is the wrapped environment's."""

    def __init__(self, env: MicrogridGymnax) -> None:
        self._env = env

    def __getattr__(self, name: str) -> Any:
        if name == "_env":  # not yet set (a copy being built): no recursion into it
            raise AttributeError(name)
        return getattr(self._env, name)

    @partial(jax.jit, static_argnums=(0,))
    def step(self, key: jax.Array, state: GymnaxState, action: jax.Array, params: GymnaxParams | None = None):
        obs, state, reward, terminated, truncated, info = self._env.step(key, state, action, params)
        return obs, state, reward, terminated | truncated, info

    @partial(jax.jit, static_argnums=(0,))
    def reset(self, key: jax.Array, params: GymnaxParams | None = None):
        return self._env.reset(key, params)


def five_value_step(env: MicrogridGymnax) -> FiveValueStep:
    """``env`` for learners written against gymnax 0.0.9's ``step`` (e.g. rejax 0.1.3)."""
    return FiveValueStep(env)


__all__ = ["FiveValueStep", "GymnaxParams", "GymnaxState", "MicrogridGymnax", "five_value_step"]
