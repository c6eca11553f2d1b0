"""The environment in the JAX RL ecosystem as it is, tested with the released libraries: the gymnax view (and
rejax's SAC training on it), the JaxMARL ``MultiAgentEnv`` under its ``LogWrapper``, and the Gymnasium
registration and vector environment against ``SyncVectorEnv`` of the same copies."""

from __future__ import annotations

import warnings

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from jaxmg.env.environment import faults_in_axes, with_faults
from jaxmg.env.wrappers.gymnasium import CASE_IDS, MicrogridGymEnv, MicrogridVectorEnv
from jaxmg.env.wrappers.gymnax import MicrogridGymnax, five_value_step


@pytest.mark.slow  # in the slow tier to keep the README's test command in budget
def test_the_gymnax_views_reset_step_and_batch_over_faults_through_the_params(env_and_params):
    env, params = env_and_params
    single, multi = MicrogridGymnax(env, params), MicrogridGymnax(env, params, view="multi")
    p = single.default_params
    assert p.max_steps_in_episode == env.config.episode_steps
    m_obs, _ = multi.reset(jax.random.key(0), p)
    assert m_obs.shape == (env.n_agents, env.observation_size)
    assert multi.observation_space(p).shape == m_obs.shape and single.action_space(p).shape == (env.n_agents,)
    # Meter noise batched through the params (the faults only, jaxmg.env.environment.faults_in_axes): two
    # copies, one noiseless, one with 1 % noise.
    faults = jax.tree_util.tree_map(
        lambda a, b: jnp.stack([a, b]), params.faults, with_faults(params, noise_std=0.01).faults
    )  # fmt: skip
    batched = p.replace(env=params.replace(faults=faults))
    axes = p.replace(env=faults_in_axes(params), max_steps_in_episode=None)
    obs_b, state_b = jax.vmap(single.reset, in_axes=(None, axes))(jax.random.key(2), batched)
    assert bool(single.observation_space(p).contains(obs_b[0]))
    step = jax.vmap(five_value_step(single).step, in_axes=(None, 0, None, axes))
    obs_b, state_b, reward, done, info = step(jax.random.key(3), state_b, jnp.zeros(3), batched)
    assert obs_b.shape == (2, env.n_agents * env.observation_size) and not np.asarray(done).any()
    np.testing.assert_allclose(reward, info["agent_rewards"].sum(axis=1), rtol=1e-6)  # the global reward
    assert np.asarray(state_b.time).tolist() == [1, 1]
    deviation = np.abs(np.asarray(obs_b)[:, : env.observed_voltage_width] - 1.0)
    assert deviation[0].max() < deviation[1].max()


@pytest.mark.slow
def test_rejax_sac_trained_on_the_gymnax_view_beats_no_control_on_held_out_cases(env_and_params):
    from rejax import SAC

    from jaxmg.env.controllers import no_control
    from jaxmg.runs.evaluation import rollouts, summarize

    env, params = env_and_params
    gymnax_env = MicrogridGymnax(env, params)
    algo = SAC.create(
        env=five_value_step(gymnax_env), env_params=gymnax_env.default_params, total_timesteps=24_000,
        num_envs=16, eval_freq=24_000, buffer_size=24_000, fill_buffer=2_048, batch_size=256,
        normalize_observations=True, num_epochs=8,
    )  # fmt: skip
    train_state, _ = jax.jit(algo.train)(jax.random.key(0))
    act = algo.make_act(train_state)

    def policy(obs, carry):  # a plain function of the flat observation, scored by the project's own rule
        return jnp.reshape(act(jnp.reshape(obs, (-1,)), jax.random.key(0)), (env.n_agents,)), carry

    cases = env.config.test_attacks.sample(64)
    trained = summarize(env, params, cases, rollouts(env, params, cases, policy, jnp.zeros(())))
    none = summarize(env, params, cases, rollouts(env, params, cases, *no_control(env)))
    assert trained["recovery_rate"] > none["recovery_rate"] + 0.2
    assert trained["reward_global"]["mean"] > none["reward_global"]["mean"]


@pytest.mark.slow
def test_a_jaxmarl_log_wrapper_rollout_runs_under_jit_and_vmap(env_and_params):
    from jaxmarl.wrappers.baselines import LogWrapper

    from jaxmg.env.wrappers.jaxmarl import MicrogridMultiAgentEnv

    env, params = env_and_params
    marl = MicrogridMultiAgentEnv(env, params)
    assert marl.agents == ["MG1", "MG2", "MG3"] and marl.action_space("MG2").shape == (1,)
    logged, n = LogWrapper(marl), 4
    _, state = jax.vmap(logged.reset)(jax.random.split(jax.random.key(0), n))

    def body(state, key):
        actions = {a: jnp.zeros((n, 1)) for a in marl.agents}
        _, state, _, dones, info = jax.vmap(logged.step)(jax.random.split(key, n), state, actions)
        return state, (info["returned_episode"], info["returned_episode_returns"], dones["__all__"])

    steps = env.config.episode_steps + 2
    _, (ended, returns, done) = jax.jit(lambda s: jax.lax.scan(body, s, jax.random.split(jax.random.key(1), steps)))(
        state
    )
    assert np.asarray(done)[env.config.episode_steps - 1].all() and not np.asarray(done)[0].any()
    finished = np.asarray(returns)[env.config.episode_steps - 1]
    assert np.asarray(ended)[env.config.episode_steps - 1].all() and np.all(finished < 0)


def test_every_shipped_case_has_a_gymnasium_id_and_the_made_env_passes_check_env(env_and_params):
    assert set(CASE_IDS) == {"ieee123_3mg", "ieee13_2mg", "ieee8500_4mg"}
    assert all(env_id in gymnasium.registry for env_id in CASE_IDS.values())
    spec = gymnasium.spec(CASE_IDS["ieee123_3mg"])
    env = MicrogridGymEnv(*env_and_params)
    env.spec = spec
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        check_env(env, skip_render_check=True)


@pytest.mark.slow
def test_the_vector_env_gives_sync_vector_envs_transitions_from_one_compiled_program(env_and_params):
    env, params = env_and_params
    vector = MicrogridVectorEnv(3, env, params)
    sync = SyncVectorEnv(
        [lambda: MicrogridGymEnv(env, params) for _ in range(3)], autoreset_mode=AutoresetMode.SAME_STEP
    )
    obs_v, _ = vector.reset(seed=11)
    obs_s, _ = sync.reset(seed=11)
    np.testing.assert_allclose(obs_v, obs_s, atol=1e-5)
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(env.config.episode_steps + 5):  # across an automatic reset
        action = rng.uniform(-1.0, 1.0, (3, env.n_agents)).astype(np.float32)
        v, s = vector.step(action), sync.step(action)
        np.testing.assert_allclose(v[0], s[0], atol=1e-4)
        np.testing.assert_allclose(v[1], s[1], rtol=1e-4, atol=1e-4)
        np.testing.assert_array_equal(v[2], s[2])
        np.testing.assert_array_equal(v[3], s[3])
        ends += int(v[3].sum())
    assert ends == 3
    assert isinstance(
        gymnasium.make_vec(CASE_IDS["ieee13_2mg"], 2, vectorization_mode="vector_entry_point"), MicrogridVectorEnv
    )
