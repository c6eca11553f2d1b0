"""The attack environment: the must-haves of the task (steady without attack, attacks leave the band, an
integral correction restores it), the reward of paper eq. (6), automatic reset, batching, and its config."""

from __future__ import annotations

import shutil

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.env.attacks import scenarios
from jaxmg.env.controllers import integral_controller, no_control
from jaxmg.env.environment import load_env_config
from jaxmg.env.rollout import run_episode
from jaxmg.errors import DataError
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, load_case, network_data_root


def _episode(env, params, scenario, policy=None, carry=None):
    if policy is None:
        policy, carry = no_control(env)
    return jax.jit(lambda s, c: run_episode(env, params, s, policy, c))(scenario, carry)


def _attack(gfm_index: int, dv: float, start: float = 1.0, duration: float = 100.0):
    return scenarios(gfm_index=[gfm_index], dv=[dv], dp=[0.0], start_s=[start], duration_s=[duration]).take(0)


def test_no_attack_no_action_stays_at_the_steady_state(env_and_params):
    env, params = env_and_params
    trajectory = _episode(env, params, _attack(0, 0.0, start=1e3))
    deviation = float(jnp.max(jnp.abs(trajectory.voltage - params.v_steady)))
    print(f"no attack, no action: max |V - V_ss| over the episode {deviation:.2e} pu")
    assert deviation < 1e-4
    assert float(jnp.max(jnp.abs(trajectory.reward))) == 0.0


def _outside(env, params, trajectory) -> np.ndarray:
    ratio = np.asarray(trajectory.voltage / params.v_steady).reshape(env.config.episode_steps, -1)
    return np.any(np.abs(ratio - 1.0) > float(params.band), axis=-1)


@pytest.mark.parametrize("gfm_index", [0, 1, 2])
def test_a_5pct_attack_leaves_the_band_and_an_integral_correction_restores_it(env_and_params, gfm_index):
    env, params = env_and_params
    scenario = _attack(gfm_index, -0.05)
    first_after = round(1.0 / env.config.control_interval_s)  # index of the step ending just after t_a
    outside = _outside(env, params, _episode(env, params, scenario))
    assert not outside[:first_after].any()
    assert outside[first_after + 1 :].all(), "the uncontrolled attack must keep voltages out of the band"

    agent = env.agent_gfm_index.index(gfm_index)
    policy, carry = integral_controller(env, params, agents=(agent,))
    controlled = _outside(env, params, _episode(env, params, scenario, policy, carry))
    recovered_by = first_after + 10
    assert not controlled[recovered_by:].any(), f"integral control on agent {agent} must restore the band"
    print(f"GFM position {gfm_index}: out of band at steps {np.flatnonzero(controlled).tolist()} with integral control")


def test_reward_is_paper_eq6(env_and_params):
    env, params = env_and_params
    scenario = _attack(1, -0.04, start=0.5)
    actions = 0.3 * jnp.sin(jnp.arange(env.config.episode_steps * env.n_agents)).reshape(-1, env.n_agents)

    def replay(obs, k):
        return actions[k], k + 1

    trajectory = _episode(env, params, scenario, replay, jnp.int32(0))
    voltage = np.asarray(trajectory.voltage, np.float64)
    steady = np.asarray(params.v_steady, np.float64)
    time = (np.arange(env.config.episode_steps) + 1) * env.config.control_interval_s
    c, q, band = float(params.invalid_action_weight), float(params.voltage_weight), float(params.band)
    scale = float(params.v_correction_scale)
    for k, t in enumerate(time):
        for a in range(env.n_agents):
            if t <= 0.5 + 1e-9:
                expected = -c * abs(float(actions[k, a]) * scale)
            elif np.any(np.abs(voltage[k, a] / steady[a] - 1) > band):
                expected = -q * np.linalg.norm(voltage[k, a] - steady[a], axis=-1).sum()
            else:
                expected = 0.0
            assert float(trajectory.reward[k, a]) == pytest.approx(expected, rel=1e-4, abs=1e-6), (k, a)
    assert bool(trajectory.attacked[5]) and not bool(trajectory.attacked[4])


def test_step_resets_automatically_at_the_episode_end(env_and_params):
    env, params = env_and_params
    step = jax.jit(env.step)
    key = jax.random.key(0)
    obs, state = env.reset(key, params)
    chex.assert_shape(obs, (env.n_agents, env.observation_size))
    for k in range(env.config.episode_steps):
        key, subkey = jax.random.split(key)
        obs, state, _reward, terminated, truncated, _ = step(subkey, state, jnp.full(env.n_agents, 0.1), params)
        assert bool(truncated) == (k == env.config.episode_steps - 1)
        assert not bool(terminated)
    assert int(state.time_step) == 0
    np.testing.assert_allclose(np.asarray(obs[:, :9]), 1.0, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(obs[:, 9]), 0.0)


def test_vmapped_steps_over_a_batch_of_attacks(env_and_params):
    env, params = env_and_params
    n = 4
    keys = jax.random.split(jax.random.key(1), n)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    actions = jnp.zeros((n, env.n_agents))
    for _ in range(12):
        obs, state, reward, _terminated, _truncated, info = step(keys, state, actions, params)
    chex.assert_shape(obs, (n, env.n_agents, env.observation_size))
    chex.assert_shape(reward, (n, env.n_agents))
    chex.assert_type([obs, reward], jnp.float32)
    assert bool(jnp.all(info["converged"]))
    np.testing.assert_allclose(np.asarray(info["global_reward"]), np.asarray(reward.sum(-1)), rtol=1e-6)


def test_attack_switches_on_at_its_instant_and_off_after_its_duration(env_and_params):
    env, params = env_and_params
    _, state = env.reset_to(_attack(2, 0.03, start=0.44, duration=0.2), params)
    nominal = params.model.nominal_set_points().v_set
    dt = env.config.integration_step_s
    applied = []
    for k in range(8):
        points = env.set_points(state.replace(time_step=jnp.int32(k)), jnp.zeros(env.n_agents), params)
        applied.append(np.asarray(points.v_set - nominal))
    offsets = np.concatenate(applied)[:, 2]
    active = np.flatnonzero(offsets)
    assert active[0] * dt == pytest.approx(0.44, abs=dt / 2)
    assert (active[-1] + 1 - active[0]) * dt == pytest.approx(0.2, abs=dt / 2)
    np.testing.assert_allclose(offsets[active], 0.03, rtol=1e-6)
    assert np.all(np.concatenate(applied)[:, :2] == 0)


def test_test_distribution_is_reproducible_in_range_and_apart_from_the_pool(env_and_params):
    env, params = env_and_params
    dist = env.config.test_attacks
    first, again = dist.sample(600), dist.sample(600)
    for a, b in zip(jax.tree_util.tree_leaves(first), jax.tree_util.tree_leaves(again), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    attacked = np.asarray(first.attacked)  # per GFM: the test cases attack one GFM each
    assert attacked.sum(axis=1).tolist() == [1] * 600
    dv = np.asarray(first.dv)[attacked]
    magnitude = np.abs(dv)
    assert magnitude.min() >= dist.dv_magnitude[0] and magnitude.max() <= dist.dv_magnitude[1]
    assert set(np.argmax(attacked, axis=1).tolist()) == set(dist.gfm_indices)
    assert 0.3 < np.mean(dv > 0) < 0.7
    start = np.asarray(first.start_s)[attacked]
    assert start.min() >= dist.start_s[0] and start.max() <= dist.start_s[1]
    pool = np.asarray(params.scenarios.dv)[np.asarray(params.scenarios.attacked)]
    assert not np.isin(dv, pool).any()
    assert len(params.scenarios) == 7


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ("gfm = 7\ndv = -0.05", "gfm = 8\ndv = -0.05", "attack_pool[2].gfm"),
        ("control_interval_s = 0.1", "control_interval_s = 0.07", "timing.integration_step_s"),
        ("band = 0.01", "band = -0.01", "reward.band"),
        ("start_s = [0.5, 1.5]", "start_s = [1.5, 0.5]", "test_attacks.start_s"),
    ],
)
def test_a_bad_environment_file_names_file_field_and_value(tmp_path, old, new, field):
    root = tmp_path / "network_data"
    shutil.copytree(network_data_root(), root)
    path = root / DEFAULT_ISLANDED_CASE / "environment.toml"
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(DataError) as error:
        load_env_config(load_case(root / DEFAULT_ISLANDED_CASE))
    message = str(error.value)
    assert "environment.toml" in message and field in message


# Both infinities in one action: one compilation fewer than a case each.
@pytest.mark.parametrize("bad", [(np.nan, 0.0), (np.inf, -np.inf)], ids=["nan", "inf"])
def test_a_non_finite_action_is_a_failed_step_that_leaves_nothing_non_finite(env_and_params, bad):
    env, params = env_and_params
    _, state = env.reset_to(_attack(0, -0.05, start=0.0), params)
    action = jnp.array([bad[0], 0.2, bad[1]], jnp.float32)
    obs, next_state, reward, terminated, truncated, info = jax.jit(env.step_env)(state, action, params)
    for name, value in {"obs": obs, "reward": reward, "voltage": next_state.voltage, "action": info["action"]}.items():
        assert bool(jnp.all(jnp.isfinite(value))), name
    assert bool(terminated) and not bool(truncated)
    assert not bool(info["action_valid"]) and bool(info["converged"])
    finite = jnp.where(jnp.isfinite(action), action, 0.0)  # the bad ones as 0
    np.testing.assert_array_equal(np.asarray(info["action"]), np.asarray(finite))
    obs, state, reward, terminated, _, _ = jax.jit(env.step)(jax.random.key(0), state, action, params)
    assert bool(terminated) and int(state.time_step) == 0, "step starts a fresh episode after a failed one"
    assert bool(jnp.all(jnp.isfinite(obs))) and bool(jnp.all(jnp.isfinite(reward)))
    _, _, _, terminated, _, info = jax.jit(env.step_env)(state, jnp.zeros(env.n_agents), params)
    assert not bool(terminated) and bool(info["action_valid"])
