"""The Gymnasium and PettingZoo wrappers pass their libraries' own API checkers."""

from __future__ import annotations

import warnings

import numpy as np
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

from jaxmg.env.wrappers.gymnasium import MicrogridGymEnv
from jaxmg.env.wrappers.pettingzoo import MicrogridParallelEnv


def test_gymnasium_env_passes_check_env(env_and_params):
    env = MicrogridGymEnv(*env_and_params)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs.shape == (env.env.n_agents * env.env.observation_size,)
    total = 0.0
    for _ in range(env.env.config.episode_steps):
        obs, reward, terminated, truncated, info = env.step(np.zeros(3, np.float32))
        total += reward
    assert truncated and not terminated
    np.testing.assert_allclose(info["global_reward"], info["agent_rewards"].sum(), rtol=1e-6)
    assert total < 0  # every pool attack leaves the band when nobody corrects it


def test_pettingzoo_env_passes_parallel_api_test(env_and_params):
    env = MicrogridParallelEnv(*env_and_params)
    parallel_api_test(env, num_cycles=45)
    observations, _ = env.reset(seed=1)
    assert sorted(observations) == ["MG1", "MG2", "MG3"]
    assert observations["MG2"].shape == (10,)


def test_a_nan_action_ends_the_wrapped_episode_with_finite_numbers(env_and_params):
    gym_env = MicrogridGymEnv(*env_and_params)
    gym_env.reset(seed=0)
    obs, reward, terminated, truncated, info = gym_env.step(np.array([np.nan, 0.0, 0.1], np.float32))
    assert np.all(np.isfinite(obs)) and np.isfinite(reward)
    assert terminated and not truncated and not info["action_valid"]

    zoo = MicrogridParallelEnv(*env_and_params)
    zoo.reset(seed=0)
    observations, rewards, terminations, _, infos = zoo.step({"MG1": 0.0, "MG2": np.nan, "MG3": 0.0})
    assert all(np.all(np.isfinite(o)) for o in observations.values())
    assert not infos["MG1"]["action_valid"]
    assert all(np.isfinite(r) for r in rewards.values())
    assert all(terminations.values()) and zoo.agents == []
