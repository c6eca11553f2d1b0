"""A ``gymnasium.Env`` over one episode at a time: the centralized view of the multi-agent environment.

Observation: every agent's observation, concatenated (agent-major, float32 as Gymnasium's spaces are; voltage
ratios bounded to [0, 2]; ``env.observation_mask`` marks the padding of a smaller microgrid). Action: one
correction per agent in [-1, 1]. Reward: the global reward (the sum over agents). Each ``reset`` draws an
attack from the training pool with the env's seeded NumPy generator, or takes
``options={"scenario": AttackScenario}``.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

from jaxmg.env.environment import EnvParams, MicrogridEnv, make
from jaxmg.env.wrappers import agent_observation_bounds, episode_scenario
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE


class MicrogridGymEnv(gymnasium.Env):
    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium.Env declares it per instance)

    def __init__(
        self, env: MicrogridEnv | None = None, params: EnvParams | None = None, case: str = DEFAULT_ISLANDED_CASE
    ):
        if (env is None) != (params is None):
            raise ValueError("pass both env and params, or neither")
        if env is None:
            env, params = make(case)
        elif params is None:
            raise ValueError("an environment given without its params: pass both, or neither")
        self.env, self.params = env, params
        low, high = agent_observation_bounds(self.env)
        n = self.env.n_agents
        self.observation_space = gymnasium.spaces.Box(np.tile(low, n), np.tile(high, n), dtype=np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (n * self.env.action_size,), dtype=np.float32)
        self._reset_to = jax.jit(self.env.reset_to)
        self._step = jax.jit(self.env.step_env)
        self._state = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        scenario = episode_scenario(self.params, self.np_random, options)
        obs, self._state = self._reset_to(scenario, self.params)
        return self._observation(obs), {"scenario": scenario}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        action = jnp.asarray(np.asarray(action, self.params.v_steady.dtype).reshape(self.env.n_agents))
        obs, self._state, reward, terminated, truncated, info = self._step(self._state, action, self.params)
        info = {key: np.asarray(value) for key, value in info.items()}
        info["agent_rewards"] = np.asarray(reward)
        return self._observation(obs), float(info["global_reward"]), bool(terminated), bool(truncated), info

    @staticmethod
    def _observation(obs: jax.Array) -> np.ndarray:
        return np.asarray(obs, np.float32).reshape(-1)
