"""The recovery rule in one place (exact and smooth) and the clairvoyant oracle that tells physically
unrecoverable cases from missed ones."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evaluate import benchmark
from jaxmg.env.attacks import scenarios
from jaxmg.env.controllers import integral_controller
from jaxmg.env.environment import make
from jaxmg.env.oracle import TARGET_SHARE_OF_BAND, best_corrections
from jaxmg.env.recovery import RECOVERY_STEPS, band_excess, judged_steps, recovered_mask
from jaxmg.runs import suite
from jaxmg.runs.evaluation import recovered, rollouts


def test_the_judged_window_is_one_rule_for_numpy_and_traced_jax():
    start = np.array([0.5, 1.04, 3.0])
    window = judged_steps(start, 0.1, 40)
    traced = jax.jit(lambda s: judged_steps(s, 0.1, 40))(jnp.asarray(start))
    np.testing.assert_array_equal(window, np.asarray(traced))
    # The first judged observation is the end of the interval RECOVERY_STEPS after the attack's.
    first = np.argmax(window, axis=1)
    np.testing.assert_array_equal(first, [RECOVERY_STEPS + 4, RECOVERY_STEPS + 10, RECOVERY_STEPS + 29])
    # recovered_mask judges exactly that window: a deviation just before it is forgiven, one inside it is not.
    ratio = np.ones((2, 40, 1))
    ratio[0, RECOVERY_STEPS + 3, 0] = 1.02
    ratio[1, RECOVERY_STEPS + 4, 0] = 1.02
    np.testing.assert_array_equal(recovered_mask(ratio, np.array([0.5, 0.5]), 0.1, 0.01), [True, False])


def test_band_excess_is_zero_inside_the_margin_and_quadratic_beyond_it():
    judged = jnp.array([False, True, True])
    deviation = jnp.array([[0.05, 0.0], [0.007, -0.0075], [0.0, -0.012]])  # step 0 is not judged
    assert float(band_excess(deviation[:2], judged[:2], 0.01)) == 0.0  # 0.8 % and less: inside 0.8 of the band
    expected = ((0.012 - 0.008) / 0.01) ** 2
    assert float(band_excess(deviation, judged, 0.01)) == pytest.approx(expected, rel=1e-5)
    grad = jax.grad(lambda d: band_excess(d, judged, 0.01))(deviation)
    assert float(grad[2, 1]) == pytest.approx(-2 * (0.012 - 0.008) / 0.01**2, rel=1e-4)
    assert float(jnp.abs(grad[:2]).sum()) == 0.0


@pytest.fixture(scope="module")
def absolute_env(islanded_case):
    return make(islanded_case, action_mode="absolute")


@pytest.mark.slow
def test_the_oracle_shares_an_offset_beyond_one_agents_authority_that_integral_control_cannot_cancel(
    absolute_env,
):
    env, params = absolute_env
    # +13 % on GFM 7's Vset, beyond its owner's +-6 % authority (the limiter caps the set-point): every integral
    # gain leaves the buses outside the band, but the two other owners can pull the islanded grid back.
    attack = scenarios(gfm_index=[2], dv=[0.13], dp=[0.0], start_s=[1.0], duration_s=[10.0])
    for gain in (0.4, 1.5):
        integral = rollouts(env, params, attack, *integral_controller(env, params, gain=gain))
        assert not recovered(env, params, integral, attack)[0]
    search = jax.jit(jax.vmap(lambda s, k: best_corrections(env, params, s, k, steps=100)))
    result = search(attack, jax.random.split(jax.random.key(0), 1))
    assert recovered(env, params, result.trajectory, attack)[0]
    assert float(result.loss[0]) == 0.0  # inside 0.8 of the band at every judged step
    deviation = np.abs(np.asarray(result.trajectory.voltage / params.v_steady) - 1.0)[0, 10 + RECOVERY_STEPS :]
    assert deviation.max() <= TARGET_SHARE_OF_BAND * float(params.band) + 1e-6
    action = np.asarray(result.action[0])
    assert np.all(action[:9] == 0.0) and np.all(np.abs(action) <= 1.0)  # nothing before the attack's interval
    gfm_of_agent = np.array(env.agent_gfm_index)
    neighbours = action[20:, gfm_of_agent != 2]
    assert np.all(neighbours < -0.2)  # the neighbours lower their Vset to pull the raised island back


@pytest.mark.slow
def test_the_oracle_cannot_hold_the_frequency_band_against_a_pset_attack_with_vset_alone(absolute_env, islanded_case):
    env, params = absolute_env
    base_hz = islanded_case.base.frequency_hz
    attack = scenarios(gfm_index=[1], dv=[0.0], dp=[0.2], start_s=[1.0], duration_s=[10.0])
    band = env.config.frequency_band_hz / base_hz
    search = jax.jit(jax.vmap(lambda s, k: best_corrections(env, params, s, k, steps=100, frequency_band_pu=band)))
    result = search(attack, jax.random.split(jax.random.key(0), 1))
    assert float(result.loss[0]) > 1.0
    assert not recovered(env, params, result.trajectory, attack, "voltage_and_frequency", base_hz)[0]
    settled = np.abs(np.asarray(result.trajectory.frequency)[0, -10:] - 1.0).max() * base_hz
    assert settled > env.config.frequency_band_hz  # still outside +-15 mHz at the episode's end


def test_the_oracle_refuses_an_environment_whose_actions_are_not_the_corrections(absolute_env):
    env, params = absolute_env
    attack = scenarios(gfm_index=[0], dv=[0.05], dp=[0.0], start_s=[1.0], duration_s=[10.0]).take(0)
    incremental = dataclasses.replace(env, config=dataclasses.replace(env.config, action_mode="incremental"))
    for wrong in (incremental, env.with_arming_level(0.006)):
        with pytest.raises(ValueError, match="absolute-action environment without the owners' alarm"):
            best_corrections(wrong, params, attack, jax.random.key(0))


def test_with_the_oracle_off_no_recoverable_share_is_claimed_unless_a_controller_recovered_every_case(absolute_env):
    env, params = absolute_env
    family = env.config.test_families[0]
    attack = scenarios(gfm_index=[0, 0, 0], dv=[0.05] * 3, dp=[0.0] * 3, start_s=[1.0] * 3, duration_s=[10.0] * 3)
    rows = {"a": {"recovered_cases": [1, 0, 0]}, "b": {"recovered_cases": [1, 1, 0]}}
    report = suite.recoverability(env, params, family, attack, rows, 60.0, steps=0)
    assert report["oracle"] == "skipped" and report["oracle_searched"] == 0
    assert report["recoverable_rate"] is None and report["oracle_recovered"] is None
    assert report["recovered_by_a_controller_rate"] == pytest.approx(2 / 3)
    assert report["recovery_of_recoverable"] == {"a": None, "b": None}
    assert f"| {family.name} | not searched (66.7% by a controller" in benchmark.recoverability_markdown(
        {family.name: report}, 0
    )
    everyone = {"a": {"recovered_cases": [1, 0, 1]}, "b": {"recovered_cases": [1, 1, 0]}}
    report = suite.recoverability(env, params, family, attack, everyone, 60.0, steps=0)
    assert report["oracle"] == "not needed" and report["recoverable_rate"] == 1.0
    assert report["recovery_of_recoverable"] == {"a": pytest.approx(2 / 3), "b": pytest.approx(2 / 3)}
    assert benchmark.recoverability_line("f", report).startswith("f: recoverable 100.0% (a controller recovered every")
