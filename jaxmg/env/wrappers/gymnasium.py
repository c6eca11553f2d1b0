"""Gymnasium environments: the centralized view of the multi-agent environment, one episode at a time
(:class:`MicrogridGymEnv`) or as a vector of copies that runs as one vmapped JAX program
(:class:`MicrogridVectorEnv`), registered under one id per shipped case (:data:`CASE_IDS`) when this module
is imported: ``gymnasium.make("jaxmg/IEEE123-3MG-v0")`` and ``gymnasium.make_vec("jaxmg/IEEE123-3MG-v0",
256)`` after ``import jaxmg.env.wrappers.gymnasium``, or with the module in the id
(``"jaxmg.env.wrappers.gymnasium:jaxmg/IEEE123-3MG-v0"``).

Observation: every agent's observation, concatenated (agent-major, float32 as Gymnasium's spaces are; voltage
ratios bounded to [0, 2]; ``env.observation_mask`` marks the padding of a smaller microgrid). Action: one
correction per agent in [-1, 1]. Reward: the global reward (the sum over agents). Each ``reset`` draws an
attack from the training pool with the env's seeded NumPy generator, or takes
``options={"scenario": AttackScenario}``. The vector environment draws each copy's attacks with a generator
seeded as ``SyncVectorEnv`` seeds its copies (``seed + i``), and resets a finished copy in the same step
(Gymnasium's ``SAME_STEP`` autoreset: the last observation is in ``infos["final_obs"]``), so it gives the
transitions of ``SyncVectorEnv`` of :class:`MicrogridGymEnv` copies in that mode, from one compiled program.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode

from jaxmg.env.environment import EnvParams, MicrogridEnv, make
from jaxmg.env.wrappers import agent_observation_bounds, episode_scenario
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE

# The shipped cases with an environment, by their Gymnasium id.
CASE_IDS = {
    "ieee123_3mg": "jaxmg/IEEE123-3MG-v0",
    "ieee13_2mg": "jaxmg/IEEE13-2MG-v0",
    "ieee8500_4mg": "jaxmg/IEEE8500-4MG-v0",
}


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
        self.observation_space, self.action_space = self.spaces(self.env)
        self._reset_to = jax.jit(self.env.reset_to)
        self._step = jax.jit(self.env.step_env)
        self._state = None

    @staticmethod
    def spaces(env: MicrogridEnv) -> tuple[gymnasium.spaces.Box, gymnasium.spaces.Box]:
        """The observation and action spaces of one copy of ``env``'s centralized view."""
        low, high = agent_observation_bounds(env)
        n = env.n_agents
        observation = gymnasium.spaces.Box(np.tile(low, n), np.tile(high, n), dtype=np.float32)
        return observation, gymnasium.spaces.Box(-1.0, 1.0, (n * env.action_size,), dtype=np.float32)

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


class MicrogridVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` copies of :class:`MicrogridGymEnv` stepped as one vmapped JAX program (module docstring).

    Args:
        num_envs: copies.
        env: the environment; with ``params``, or neither (then ``case`` is made).
        params: its params.
        case: the case to make when no environment is given.
    """

    metadata: dict[str, Any] = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}  # noqa: RUF012

    def __init__(
        self,
        num_envs: int,
        env: MicrogridEnv | None = None,
        params: EnvParams | None = None,
        case: str = DEFAULT_ISLANDED_CASE,
    ):
        if (env is None) != (params is None):
            raise ValueError("pass both env and params, or neither")
        if env is None or params is None:
            env, params = make(case)
        self.env, self.params, self.num_envs = env, params, int(num_envs)
        single = MicrogridGymEnv.spaces(env)
        self.single_observation_space, self.single_action_space = single
        self.observation_space = gymnasium.vector.utils.batch_space(single[0], self.num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(single[1], self.num_envs)
        self._reset = jax.jit(self._reset_copies)
        self._advance = jax.jit(self._advance_copies)
        self._rngs = [seeding.np_random()[0] for _ in range(self.num_envs)]
        self._next = np.zeros(self.num_envs, np.int32)
        self._state = None

    def _reset_copies(self, attacks: jax.Array, params: EnvParams):
        """Every copy started on its attack of the pool (indices ``attacks``)."""
        return jax.vmap(self.env.reset_to, in_axes=(0, None))(params.scenarios.take(attacks), params)

    def _advance_copies(self, state, action: jax.Array, next_attacks: jax.Array, params: EnvParams):
        """One step of every copy, and a finished copy started again on its next attack, in one program."""
        obs, state, _, terminated, truncated, info = jax.vmap(self.env.step_env, in_axes=(0, 0, None))(
            state, action, params
        )
        done = terminated | truncated
        fresh_obs, fresh = self._reset_copies(next_attacks, params)

        def pick(new, old):
            return jnp.where(jnp.reshape(done, (-1,) + (1,) * (old.ndim - 1)), new, old)

        return pick(fresh_obs, obs), obs, jax.tree_util.tree_map(pick, fresh, state), terminated, truncated, info

    def _draw(self, copies) -> None:
        """The next attack of each of ``copies``, from its own generator (the draw its reset would make)."""
        for k in copies:
            self._next[k] = int(self._rngs[k].integers(len(self.params.scenarios)))

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        """Every copy at the start of an episode; ``seed`` (one for all, ``seed + i`` each, or one per copy)
        reseeds the copies' attack draws. Options are refused: every copy draws from the training pool."""
        if options:
            raise ValueError(f"MicrogridVectorEnv.reset takes no options, got {sorted(options)}")
        super().reset(seed=seed if isinstance(seed, int) else None)
        if seed is not None:
            seeds = seed if isinstance(seed, list) else [seed + k for k in range(self.num_envs)]
            self._rngs = [seeding.np_random(s)[0] for s in seeds]
        copies = range(self.num_envs)
        self._draw(copies)
        obs, self._state = self._reset(jnp.asarray(self._next), self.params)
        self._draw(copies)  # each copy's attack after its first episode
        return self._observations(obs), {}

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        shape = (self.num_envs, self.env.n_agents)
        action = jnp.asarray(np.asarray(actions, self.params.v_steady.dtype).reshape(shape))
        returned, obs, self._state, terminated, truncated, info = self._advance(
            self._state, action, jnp.asarray(self._next), self.params
        )
        returned, obs, terminated, truncated, infos = jax.device_get((returned, obs, terminated, truncated, info))
        done = terminated | truncated
        if done.any():
            infos["final_obs"], infos["_final_obs"] = self._observations(obs), done
            self._draw(np.flatnonzero(done))
        return self._observations(returned), infos["global_reward"].astype(np.float64), terminated, truncated, infos

    def _observations(self, obs: jax.Array) -> np.ndarray:
        return np.asarray(obs, np.float32).reshape(self.num_envs, -1)


def register_environments() -> None:
    """Register every shipped case under its :data:`CASE_IDS` id (single and vector entry points). Importing
    this module does it, so ``gymnasium.make("jaxmg.env.wrappers.gymnasium:jaxmg/IEEE123-3MG-v0")`` (module
    before the id) works in a fresh process."""
    for case, env_id in CASE_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                env_id,
                entry_point="jaxmg.env.wrappers.gymnasium:MicrogridGymEnv",
                vector_entry_point="jaxmg.env.wrappers.gymnasium:MicrogridVectorEnv",
                kwargs={"case": case},
                max_episode_steps=None,
                disable_env_checker=False,
            )


register_environments()
