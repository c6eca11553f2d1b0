"""Measurement and communication faults of the environment (``EnvParams.faults``): off, they change nothing;
on, each does what its docstring says, per agent, reproducibly from the reset key, batched under ``vmap``."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.env.attacks import scenarios
from jaxmg.env.controllers import integral_controller
from jaxmg.env.environment import Faults, faults_in_axes, load_env_config, with_faults
from jaxmg.env.link import MAX_CORRECTION_DELAY
from jaxmg.env.rollout import run_episode

STEPS = 12  # 1.2 s: an attack at 0.3 s and nine steps after it
# V / V_ss computed here and V / V_ss compiled within the episode may differ in the last bit (float32).
ULP = 2.5e-7


@pytest.fixture(scope="module")
def short(env_and_params):
    env, params = env_and_params
    return dataclasses.replace(env, config=dataclasses.replace(env.config, episode_steps=STEPS)), params


def _attack(gfm_index: int = 1, dv: float = -0.04, start: float = 0.3):
    return scenarios(gfm_index=[gfm_index], dv=[dv], dp=[0.0], start_s=[start], duration_s=[100.0]).take(0)


def _actions(env, seed: int = 0):
    return 0.5 * jax.random.uniform(jax.random.key(seed), (STEPS, env.n_agents), minval=-1.0, maxval=1.0)


@pytest.fixture(scope="module")
def roll(short):
    """A jitted episode of replayed actions: (params, scenario, actions, key) -> (trajectory, applied corrections)."""
    env, _ = short

    def episode(params, scenario, actions, key):
        obs, state = env.reset_to(scenario, params, key)

        def body(carry, action):
            obs, state = carry
            next_obs, state, reward, _, _, info = env.step_env(state, action, params)
            record = {
                "obs": obs,
                "next_obs": next_obs,
                "reward": reward,
                "voltage": info["voltage"],
                "action": info["action"],
                "applied": info["applied_correction"],
            }
            return (next_obs, state), record

        return jax.lax.scan(body, (obs, state), actions)[1]

    return jax.jit(episode)


def _voltage_obs(env, obs):
    return np.asarray(obs)[..., : env.observed_phases_per_agent].reshape((*obs.shape[:-1], -1, 3))


def _true_ratio(params, trajectory):
    return np.asarray(trajectory["voltage"] / params.v_steady)


def test_faults_off_observe_the_true_ratio_and_apply_the_sent_action_bitwise(short, roll):
    env, params = short
    out = roll(params, _attack(), _actions(env), jax.random.key(1))
    observed = _voltage_obs(env, out["next_obs"])
    np.testing.assert_allclose(observed, _true_ratio(params, out), rtol=ULP, atol=0)
    np.testing.assert_array_equal(out["applied"], out["action"] * params.v_correction_scale)
    np.testing.assert_array_equal(np.asarray(out["next_obs"])[..., -1], out["action"])
    # σ = 0, bias 0, p = 0, delay 0, another key: the same bits.
    zero = with_faults(params, Faults.none(env.n_agents), noise_std=0.0, dropout_prob=0.0, correction_delay=0)
    again = roll(zero, _attack(), _actions(env), jax.random.key(7))
    for name in out:
        np.testing.assert_array_equal(again[name], out[name], err_msg=name)


@pytest.mark.slow  # in the slow tier to keep the README's test command in budget
def test_run_episode_and_step_keep_working_with_raw_and_typed_keys(short):
    env, params = short
    policy, carry = integral_controller(env, params)
    noisy = with_faults(params, noise_std=0.003)
    trajectory = jax.jit(lambda k: run_episode(env, noisy, _attack(), policy, carry, k))
    a, b, c = trajectory(jax.random.key(3)), trajectory(jax.random.key(3)), trajectory(jax.random.key(4))
    np.testing.assert_array_equal(a.obs, b.obs)  # reproducible from the key
    assert not np.array_equal(a.obs, c.obs)
    assert np.all(np.isfinite(a.reward)) and bool(np.all(a.converged))
    # step() with its automatic reset, from raw (uint32) keys as from typed ones.
    for key in (jax.random.PRNGKey(0), jax.random.key(0)):
        obs, state = env.reset(key, noisy)
        step = jax.jit(env.step)
        for t in range(STEPS + 2):
            obs, state, _, terminated, _, _ = step(jax.random.fold_in(key, t), state, jnp.zeros(3), noisy)
            assert np.all(np.isfinite(obs)) and not bool(terminated)
        assert int(state.time_step) == 2  # reset after STEPS


def test_noise_has_the_requested_std_per_agent_and_the_reward_ignores_it(short, roll):
    env, params = short
    sigma = np.array([0.001, 0.002, 0.005], np.float32)
    noisy = with_faults(params, noise_std=jnp.asarray(sigma))
    actions = _actions(env)
    keys = jax.random.split(jax.random.key(11), 16)
    batched = jax.vmap(roll, in_axes=(None, None, None, 0))
    batch = batched(noisy, _attack(), actions, keys)
    error = _voltage_obs(env, batch["next_obs"]) - _true_ratio(params, batch)
    measured = error.std(axis=(0, 1, 3, 4))  # over keys, steps, buses, phases: 16 * 12 * 9 samples per agent
    print(f"noise σ requested {sigma.tolist()}, sample std {measured.tolist()}")
    np.testing.assert_allclose(measured, sigma, rtol=0.1)
    assert np.all(np.abs(error.mean(axis=(0, 1, 3, 4))) < 0.2 * sigma)
    clean = batched(params, _attack(), actions, keys)  # batched alike: the same compiled physics
    np.testing.assert_array_equal(batch["reward"], clean["reward"])
    np.testing.assert_array_equal(batch["voltage"], clean["voltage"])


def test_bias_and_spoofing_offset_only_their_agents(short, roll):
    env, params = short
    bias = jnp.array([0.0, 0.004, 0.0])
    spoofed = with_faults(params, bias=bias, spoof_offset=jnp.array([0.0, 0.0, 0.03]), spoof_start_s=0.5)
    out = roll(spoofed, _attack(), _actions(env), jax.random.key(0))
    clean = roll(params, _attack(), _actions(env), jax.random.key(0))
    np.testing.assert_array_equal(out["voltage"], clean["voltage"])
    np.testing.assert_array_equal(out["reward"], clean["reward"])
    offset = (_voltage_obs(env, out["next_obs"]) - _true_ratio(params, out)).mean(axis=(2, 3))  # (T, agents)
    time = (np.arange(STEPS) + 1) * env.config.control_interval_s
    expected = np.stack([np.zeros(STEPS), np.full(STEPS, 0.004), np.where(time > 0.5 - 1e-9, 0.03, 0.0)], axis=1)
    np.testing.assert_allclose(offset, expected, atol=1e-6)
    # The reset observation is a reading too: biased, not yet spoofed.
    np.testing.assert_allclose(_voltage_obs(env, out["obs"][0]).mean(axis=(1, 2)) - 1.0, bias, atol=1e-6)


def test_full_dropout_freezes_the_observation_and_a_stuck_sensor_freezes_from_its_time(short, roll):
    env, params = short
    scenario = _attack(dv=-0.05, start=0.2)
    out = roll(with_faults(params, dropout_prob=1.0), scenario, _actions(env), jax.random.key(0))
    observed = _voltage_obs(env, out["next_obs"])
    np.testing.assert_array_equal(observed, np.broadcast_to(_voltage_obs(env, out["obs"][0]), observed.shape))
    assert np.ptp(_true_ratio(params, out)) > 0.01, "the attack moves the true voltages"
    # The previous action in the observation is the agent's own memory: never stale.
    np.testing.assert_array_equal(np.asarray(out["next_obs"])[..., -1], out["action"])

    stuck = roll(with_faults(params, stuck_start_s=jnp.array([np.inf, 0.5, np.inf])), scenario, _actions(env), None)
    observed, true = _voltage_obs(env, stuck["next_obs"]), _true_ratio(params, stuck)
    frozen_from = 5  # the step ending at 0.6 s is the first after 0.5 s
    np.testing.assert_allclose(observed[:frozen_from, 1], true[:frozen_from, 1], rtol=ULP, atol=0)
    np.testing.assert_array_equal(observed[frozen_from:, 1], np.broadcast_to(observed[frozen_from - 1, 1], (7, 3, 3)))
    np.testing.assert_allclose(observed[:, [0, 2]], true[:, [0, 2]], rtol=ULP, atol=0)
    assert np.ptp(true[frozen_from:, 1]) > 1e-3, "the true voltages move while the sensor is stuck"

    half = roll(with_faults(params, dropout_prob=0.5), scenario, _actions(env), jax.random.key(5))
    observed, true = _voltage_obs(env, half["next_obs"]), _true_ratio(params, half)
    fresh = np.all(np.isclose(observed, true, rtol=ULP, atol=0), axis=(2, 3))
    previous = np.concatenate([_voltage_obs(env, half["obs"][:1]), observed[:-1]])
    held = np.all(observed == previous, axis=(2, 3))
    assert np.all(fresh | held) and 0 < fresh.sum() < fresh.size


@pytest.mark.parametrize("delay", [(0, 1, 3), (2, 2, 2)])
def test_a_delayed_correction_is_the_action_sent_k_steps_earlier(short, roll, delay):
    env, params = short
    out = roll(with_faults(params, correction_delay=jnp.array(delay, jnp.int32)), _attack(), _actions(env), None)
    sent = np.asarray(out["action"] * params.v_correction_scale)
    applied = np.asarray(out["applied"])
    for agent, k in enumerate(delay):
        expected = np.concatenate([np.zeros(k), sent[: STEPS - k, agent]])
        np.testing.assert_array_equal(applied[:, agent], expected.astype(applied.dtype))
    assert max(delay) <= MAX_CORRECTION_DELAY
    # The invalid-action penalty is on the action sent: the same before the attack, whatever the link did.
    clean = roll(params, _attack(), _actions(env), None)
    np.testing.assert_array_equal(out["reward"][:3], clean["reward"][:3])


def test_dropped_corrections_hold_the_last_one_received(short, roll):
    env, params = short
    out = roll(with_faults(params, correction_drop_prob=1.0), _attack(), _actions(env), None)
    np.testing.assert_array_equal(out["applied"], 0.0)  # never received one: no correction
    half = roll(with_faults(params, correction_drop_prob=0.5), _attack(), _actions(env), jax.random.key(2))
    sent = np.asarray(half["action"] * params.v_correction_scale)
    applied = np.asarray(half["applied"])
    previous = np.concatenate([np.zeros((1, env.n_agents)), applied[:-1]])
    received = applied == sent
    assert np.all(received | (applied == previous)) and 0 < received.sum() < received.size


def test_vmap_over_a_batch_of_faults_under_jit(short, roll):
    env, params = short
    settings = [
        Faults.none(env.n_agents),
        with_faults(params, noise_std=0.004, bias=0.002).faults,
        with_faults(params, correction_delay=jnp.array([1, 2, 3], jnp.int32), correction_drop_prob=0.3).faults,
        with_faults(params, dropout_prob=0.4, spoof_offset=jnp.array([0.02, 0.0, 0.0]), spoof_start_s=0.4).faults,
    ]
    batch = params.replace(faults=jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *settings))
    axes = faults_in_axes(params)
    together = jax.jit(jax.vmap(roll, in_axes=(axes, None, None, None)))(
        batch, _attack(), _actions(env), jax.random.key(9)
    )
    for i, faults in enumerate(settings):
        alone = roll(params.replace(faults=faults), _attack(), _actions(env), jax.random.key(9))
        for name in alone:
            np.testing.assert_allclose(together[name][i], alone[name], rtol=1e-5, atol=1e-6, err_msg=f"{i} {name}")
    assert not np.allclose(together["next_obs"][1], together["next_obs"][0])
    assert not np.allclose(together["applied"][2], together["applied"][0])


@pytest.mark.slow  # in the slow tier to keep the README's test command in budget
def test_episode_return_gradient_wrt_actions_is_finite_with_noise_on(short):
    env, params = short
    noisy = with_faults(params, noise_std=0.005, dropout_prob=0.2, correction_delay=1)

    def episode_return(actions):
        def replay(obs, k):
            return actions[k], k + 1

        return jnp.sum(run_episode(env, noisy, _attack(), replay, jnp.int32(0), jax.random.key(0)).reward)

    grad = np.asarray(jax.jit(jax.grad(episode_return))(_actions(env)))
    print(f"d return / d actions, noise on: max |grad| {np.max(np.abs(grad)):.3e}")
    assert np.all(np.isfinite(grad)) and np.max(np.abs(grad)) > 1e-3


def test_with_faults_checks_shapes_and_names(short):
    env, params = short
    with pytest.raises(TypeError, match="no field"):
        with_faults(params, noise=0.1)
    with pytest.raises(ValueError):
        with_faults(params, noise_std=jnp.zeros(env.n_agents + 1))
    with pytest.raises(AssertionError):
        short_bias = params.faults.replace(meters=params.faults.meters.replace(bias=jnp.zeros(2)))
        env.reset_to(_attack(), params.replace(faults=short_bias))
    same = with_faults(params).faults
    assert all(jax.tree_util.tree_leaves(jax.tree_util.tree_map(jnp.array_equal, same, params.faults)))


def test_a_quantised_meter_reports_multiples_of_its_resolution_and_changes_nothing_else(short, roll):
    env, params = short
    resolution = np.array([0.0, 0.001, 0.005], np.float32)  # agent 0's meters stay exact
    out = roll(with_faults(params, meter_resolution_pu=resolution), _attack(), _actions(env), jax.random.key(0))
    clean = roll(params, _attack(), _actions(env), jax.random.key(0))
    np.testing.assert_array_equal(out["voltage"], clean["voltage"])
    np.testing.assert_array_equal(out["reward"], clean["reward"])
    observed, exact = _voltage_obs(env, out["next_obs"]), _voltage_obs(env, clean["next_obs"])
    np.testing.assert_array_equal(observed[:, 0], exact[:, 0])
    for agent in (1, 2):
        steps = observed[:, agent] / resolution[agent]
        np.testing.assert_allclose(steps, np.round(steps), atol=1e-3)  # multiples, to float32 rounding
        assert np.all(np.abs(observed[:, agent] - exact[:, agent]) <= 0.5 * resolution[agent] + ULP)
    assert np.any(observed[:, 1:] != exact[:, 1:])
    first = _voltage_obs(env, out["obs"][0])[2] / resolution[2]  # the reset reading is metered too
    np.testing.assert_allclose(first, np.round(first), atol=1e-3)


def test_a_family_may_ask_for_a_quantised_meter(edited_case, env_and_params):
    case = edited_case("faults = { noise_std = 0.002 }", "faults = { noise_std = 0.002, meter_resolution_pu = 0.001 }")
    family = next(f for f in load_env_config(case)[0].test_families if f.name == "noise_0p2")
    faults = with_faults(env_and_params[1], **dict(family.faults)).faults
    np.testing.assert_array_equal(faults.meters.meter_resolution_pu, np.full(3, 0.001, np.float32))
