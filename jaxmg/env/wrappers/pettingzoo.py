"""A PettingZoo ``ParallelEnv``: the three microgrid owners as agents, each with its own observation.

Agents are named after their microgrids (``MG1``, ``MG2``, ``MG3``). Each observes its normalized phase
voltages, padded to the largest microgrid's (and its previous action), and returns one correction in [-1, 1];
each receives its own reward.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from pettingzoo import ParallelEnv

from jaxmg.env.environment import EnvParams, MicrogridEnv, make
from jaxmg.env.wrappers import agent_observation_bounds, episode_scenario
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE


class MicrogridParallelEnv(ParallelEnv):
    metadata: ClassVar[dict[str, Any]] = {"name": "jaxmg_microgrids_v0", "render_modes": []}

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
        self.possible_agents = list(self.env.microgrid_names)
        self.agents: list[str] = []
        low, high = agent_observation_bounds(self.env)
        self._observation_space = gymnasium.spaces.Box(low, high, dtype=np.float32)
        self._action_space = gymnasium.spaces.Box(-1.0, 1.0, (self.env.action_size,), dtype=np.float32)
        self._reset_to = jax.jit(self.env.reset_to)
        self._step = jax.jit(self.env.step_env)
        self._rng = np.random.default_rng()
        self._state = None

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        return self._observation_space

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        return self._action_space

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        scenario = episode_scenario(self.params, self._rng, options)
        obs, self._state = self._reset_to(scenario, self.params)
        self.agents = list(self.possible_agents)
        return self._per_agent(obs), {agent: {} for agent in self.agents}

    def step(self, actions: dict[str, Any]):
        if self._state is None or not self.agents:
            raise RuntimeError("call reset() before step()")
        missing = set(self.agents) - set(actions)
        if missing:
            raise KeyError(f"no action for agents {sorted(missing)}")
        action = jnp.asarray(
            np.array(
                [np.asarray(actions[a], np.float64).reshape(-1)[0] for a in self.possible_agents],
                self.params.v_steady.dtype,
            )
        )
        obs, self._state, reward, terminated, truncated, info = self._step(self._state, action, self.params)
        reward = np.asarray(reward)
        done_t, done_tr = bool(terminated), bool(truncated)
        shared = {
            "global_reward": float(info["global_reward"]),
            "converged": bool(info["converged"]),
            "action_valid": bool(info["action_valid"]),
        }
        agents = self.agents
        result = (
            self._per_agent(obs),
            {a: float(reward[k]) for k, a in enumerate(self.possible_agents)},
            {a: done_t for a in agents},
            {a: done_tr for a in agents},
            {a: dict(shared) for a in agents},
        )
        if done_t or done_tr:
            self.agents = []
        return result

    def _per_agent(self, obs: jax.Array) -> dict[str, np.ndarray]:
        rows = np.asarray(obs, np.float32)
        return {a: rows[k] for k, a in enumerate(self.possible_agents)}
