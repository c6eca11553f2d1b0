"""The owners' voltage alarm (jaxmg.env.arming): the latch and filter rule, the environment silencing unarmed
owners, the reference controllers not winding up meanwhile, and the filter in data."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.env.arming import alarm, filter_gain
from jaxmg.env.attacks import scenarios
from jaxmg.env.controllers import consensus_controller, integral_controller, microgrid_adjacency
from jaxmg.env.environment import load_env_config, make
from jaxmg.env.events import events, never_attacked
from jaxmg.env.rollout import run_episode
from jaxmg.errors import DataError

LEVEL = 0.009
LOAD_STEP = events(load_step=[0.10], load_start_s=[0.5], gfl_index=[0], gfl_step=[0.0], gfl_start_s=[0.0]).take(0)


@pytest.fixture(scope="module")
def armed_env(islanded_case):
    return make(islanded_case, arming_level=LEVEL)


def _constant(env, value: float):
    """A policy that always sends ``value``: whatever reaches the GFM is the environment's doing."""
    return (lambda obs, carry: (jnp.full(env.n_agents, value, obs.dtype), carry)), jnp.zeros(())


def _episode(env, params, scenario, policy, carry, event=None):
    return jax.jit(lambda: run_episode(env, params, scenario, policy, carry, event=event))()


def test_the_alarm_reads_bus_averages_arms_above_the_level_and_stays_armed():
    quiet, none = jnp.ones((3, 2, 3)), jnp.zeros((3, 2))
    unarmed = jnp.zeros(3, bool)
    on, _ = alarm(unarmed, none, quiet.at[1, 1, 0].set(1.0 + 2.5 * LEVEL), LEVEL, 1.0)
    assert not on.any()  # one phase alone: its bus averages 0.83 of the level
    on, filtered = alarm(unarmed, none, quiet.at[1, 1].set(1.0 - 1.01 * LEVEL), LEVEL, 1.0)
    np.testing.assert_array_equal(np.asarray(on), [False, True, False])  # only the owner whose meters saw it
    on, _ = alarm(on, filtered, quiet, LEVEL, 1.0)
    np.testing.assert_array_equal(np.asarray(on), [False, True, False])  # latched
    assert alarm(unarmed, none, quiet, 0.0, 1.0)[0].all()  # level 0: always armed (the paper's)


def test_the_filter_delays_a_step_by_one_interval_and_keeps_meter_noise_below_the_level():
    alpha = filter_gain(0.1, 0.2)
    np.testing.assert_allclose(alpha, 1.0 - np.exp(-0.5))
    assert filter_gain(0.1, 0.0) == 1.0
    step = jnp.full((1, 3, 3), 1.015)  # a 1.5 % deviation on every bus from now on
    on, filtered = alarm(jnp.zeros(1, bool), jnp.zeros((1, 3)), step, LEVEL, alpha)
    assert not on.any()
    on, _ = alarm(on, filtered, step, LEVEL, alpha)
    assert on.all()
    # Noise of 0.6 % per phase and reading (the training faults' largest), 400 steps on three buses.
    noise = 1.0 + 0.006 * jax.random.normal(jax.random.key(0), (400, 1, 3, 3))

    def body(carry, reading):
        return alarm(*carry, reading, LEVEL, alpha), None

    (on, _), _ = jax.lax.scan(body, (jnp.zeros(1, bool), jnp.zeros((1, 3))), noise)
    assert not on.any()
    (on, _), _ = jax.lax.scan(body, (jnp.zeros(1, bool), jnp.zeros((1, 3))), noise[:40] + LEVEL * 1.2)
    assert on.all()  # the same noise on a real deviation beyond the level


def test_an_unarmed_owner_sends_nothing_and_an_attack_arms_only_where_it_is_seen(armed_env):
    env, params = armed_env
    policy, carry = _constant(env, 0.5)
    benign = _episode(env, params, never_attacked(1, 3).take(0), policy, carry, event=LOAD_STEP)
    ratio = np.abs(np.asarray(benign.voltage / params.v_steady) - 1.0)
    assert 0.002 < ratio.max() < LEVEL  # the load step moves the voltages, but not past the level
    assert np.all(np.asarray(benign.action) == 0.0) and np.all(np.asarray(benign.reward) == 0.0)
    attack = scenarios(gfm_index=[1], dv=[0.05], dp=[0.0], start_s=[1.0], duration_s=[9.0]).take(0)
    attacked = _episode(env, params, attack, policy, carry)
    action = np.asarray(attacked.action)
    assert np.any(action[:, 1] != 0.0)  # the attacked owner's alarm fires
    for agent in range(env.n_agents):
        silent = action[:, agent] == 0.0
        first = int(np.argmin(silent)) if not silent.all() else len(silent)  # the step it armed at, if ever
        assert np.all(silent[:first]) and np.all(action[first:, agent] == 0.5)  # latched once armed
        assert first * env.config.control_interval_s >= 1.0  # nothing before the attack started


def test_level_zero_is_always_armed(islanded_case):
    env, params = make(islanded_case, arming_level=0.0)
    policy, carry = _constant(env, 0.3)
    trajectory = _episode(env, params, never_attacked(1, 3).take(0), policy, carry, event=LOAD_STEP)
    assert np.all(np.asarray(trajectory.action) == np.float32(0.3))


# integral in the slow tier and consensus in the long one, to keep the README's test command and the CI in budget
@pytest.mark.parametrize(
    "controller",
    [
        pytest.param("integral", marks=pytest.mark.slow),
        pytest.param("consensus", marks=[pytest.mark.slow, pytest.mark.long]),
    ],
)
def test_the_reference_controllers_do_not_wind_up_while_silent(islanded_case, armed_env, controller):
    """Under a benign load step their integrators would move (level 0); armed, they stay at 0 throughout, and
    after an attack arms them they act at once, from zero."""
    env, params = armed_env
    build = {
        "integral": lambda e: integral_controller(e, params, gain=0.4),
        "consensus": lambda e: consensus_controller(
            e, params, microgrid_adjacency(islanded_case, e), error_gain=0.4, consensus_gain=0.02
        ),
    }[controller]
    unarmed_env = env.with_arming_level(0.0)
    silent = _episode(env, params, never_attacked(1, 3).take(0), *build(env), event=LOAD_STEP)
    chasing = _episode(unarmed_env, params, never_attacked(1, 3).take(0), *build(unarmed_env), event=LOAD_STEP)
    assert np.all(np.asarray(silent.action) == 0.0)
    assert np.abs(np.asarray(chasing.action)).max() * float(params.v_correction_scale) > 1e-3
    attack = scenarios(gfm_index=[2], dv=[0.05], dp=[0.0], start_s=[1.0], duration_s=[9.0]).take(0)
    recovering = _episode(env, params, attack, *build(env))
    ratio = np.asarray(recovering.voltage / params.v_steady)
    assert np.abs(ratio[-10:] - 1.0).max() < float(params.band)  # recovered, no windup to undo


@pytest.mark.parametrize("value", [-0.1, True, "0.2"])
def test_a_bad_alarm_filter_is_one_line_naming_file_field_and_value(edited_case, value):
    text = f'"{value}"' if isinstance(value, str) else str(value).lower()
    case = edited_case("arming_filter_s = 0.2\n", f"arming_filter_s = {text}\n", 1)
    with pytest.raises(DataError) as error:
        load_env_config(case)
    message = str(error.value)
    assert "\n" not in message and "environment.toml" in message and "action.arming_filter_s" in message
    assert repr(value) in message


def test_an_alarm_level_outside_the_band_is_refused(islanded_case):
    with pytest.raises(ValueError, match="arming_level"):
        make(islanded_case, arming_level=0.01)


def test_agents_train_always_armed_and_are_deployed_behind_the_alarm(islanded_case):
    from jaxmg.rl.trainer import PRESETS, TrainConfig, Trainer, make_trainer

    config = TrainConfig(**{**PRESETS["robust"], "n_envs": 2, "total_env_steps": 2, "buffer_size": 16})
    trainer, _ = make_trainer(islanded_case, config)
    assert trainer.env.config.arming_level == 0.0 and config.arming_level == PRESETS["robust"]["arming_level"] > 0
    assert trainer.deployed_env.config.arming_level == config.arming_level
    assert make_trainer(islanded_case, TrainConfig())[0].deployed_env.config.arming_level == 0.0  # the paper's
    with pytest.raises(ValueError, match="always armed"):
        Trainer(trainer.deployed_env, config, trainer.training)
