"""Properties of the environment and of each of its extras alone (jaxmg.env.actions, arming, link, meters, history):
a batch of episodes under ``vmap`` is the loop of single episodes, an episode is a function of its key, and every
piece does what its docstring says for any input drawn here."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxmg.env.actions import finite_action, sent_correction
from jaxmg.env.arming import AlarmState, silenced, sound_alarm
from jaxmg.env.attacks import scenarios
from jaxmg.env.environment import with_faults
from jaxmg.env.history import push, start_history
from jaxmg.env.link import MAX_CORRECTION_DELAY, LinkFaults, LinkState, deliver
from jaxmg.env.meters import MeterFaults, meter_noise, read_meters

N_AGENTS, BUSES = 3, 3
STEPS = 4  # control steps of an episode: enough for every link and meter fault to act, cheap to compile
FEW = settings(max_examples=10, deadline=None)

ATTACKS = st.tuples(st.floats(-0.0625, 0.0625, width=32), st.floats(0.0625, 0.3125, width=32))  # (dv pu, start s)
unit_floats = st.floats(-1.0, 1.0, width=32, allow_subnormal=False)  # XLA on CPU flushes subnormals to 0
ratios = st.lists(st.floats(0.875, 1.125, width=32), min_size=N_AGENTS * BUSES * 3, max_size=N_AGENTS * BUSES * 3)


def _readings(values: list[float]) -> jax.Array:
    return jnp.asarray(values, jnp.float32).reshape(N_AGENTS, BUSES, 3)


# --- whole episodes ---


@pytest.fixture(scope="module")
def faulty_episode(env_and_params):
    """(env, params, episode): a short incremental episode with a two-reading history, the owners' alarm, and every
    meter and link fault on; ``episode(scenario, key)`` -> every output of every step."""
    env, params = env_and_params
    config = dataclasses.replace(env.config, episode_steps=STEPS, action_mode="incremental", observation_history=2)
    env = dataclasses.replace(env, config=config).with_arming_level(0.002)
    params = with_faults(
        params,
        noise_std=0.003,
        bias=jnp.array([0.001, -0.001, 0.0]),
        dropout_prob=0.3,
        stuck_start_s=jnp.array([jnp.inf, 0.25, jnp.inf]),
        spoof_offset=jnp.array([0.0, 0.0, 0.002]),
        spoof_start_s=0.15,
        correction_delay=jnp.array([1, 0, 2], jnp.int32),
        correction_drop_prob=0.4,
    )

    def episode(scenario, key):
        obs, state = env.reset_to(scenario, params, key)

        def body(carry, _):
            obs, state = carry
            action = jnp.tanh(20.0 * (1.0 - obs[:, 0]))  # a closed loop: what the meters show moves the action
            next_obs, state, reward, terminated, truncated, info = env.step_env(state, action, params)
            return (next_obs, state), (obs, reward, terminated, truncated, info)

        return jax.lax.scan(body, (obs, state), None, length=STEPS)[1]

    return env, params, episode


def _attacks(attacks: list[tuple[float, float]]):
    """A table of persistent attacks on the second GFM from (dv pu, start s) pairs."""
    dv, start_s = zip(*attacks, strict=True)
    return scenarios(gfm_index=[1] * len(dv), dv=dv, dp=0.0, start_s=start_s, duration_s=10.0)


def _assert_trees_equal(a, b, **tolerance: float) -> None:
    """Every leaf equal: bitwise, or within ``tolerance`` (``assert_allclose``'s rtol, atol) where given."""
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves(b), strict=True):
        where = jax.tree_util.keystr(path)
        if tolerance:
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), **tolerance, err_msg=where)
        else:
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=where)


@pytest.mark.slow
def test_a_vmapped_batch_of_episodes_is_the_loop_of_single_episodes_to_float32_rounding(faulty_episode):
    # Not bitwise: under vmap the network solves run as batched linear algebra, whose kernels sum in another order,
    # so the voltages differ in their last bit or two (even without faults, with replayed actions), and a closed
    # loop carries that into its actions. Every random draw is the same: it comes from the episode's own key.
    _, _, episode = faulty_episode
    single, batched = jax.jit(episode), jax.jit(jax.vmap(episode))

    @FEW
    @given(st.lists(ATTACKS, min_size=3, max_size=3), st.integers(0, 2**31 - 1))
    def check(attacks, seed):
        table = _attacks(attacks)
        keys = jax.random.split(jax.random.key(seed), len(attacks))
        batch = batched(table, keys)
        for k in range(len(attacks)):
            one = jax.tree_util.tree_map(lambda leaf, k=k: leaf[k], batch)
            _assert_trees_equal(one, single(table.take(k), keys[k]), rtol=1e-5, atol=2e-5)

    check()


def test_the_same_key_gives_the_same_episode_bit_for_bit_and_another_key_another(faulty_episode):
    _, _, episode = faulty_episode
    run = jax.jit(episode)
    scenario = _attacks([(-0.04, 0.1)]).take(0)
    first, again = run(scenario, jax.random.key(5)), run(scenario, jax.random.key(5))
    _assert_trees_equal(first, again)
    other = run(scenario, jax.random.key(6))
    assert not np.array_equal(np.asarray(first[0]), np.asarray(other[0]))  # the observations: noisy meters


# --- the link (jaxmg.env.link) ---


@jax.jit
def _applied(faults: LinkFaults, corrections: jax.Array, key: jax.Array, start: LinkState) -> jax.Array:
    """(T, n_agents) the correction each GFM applies as ``corrections`` (T, n_agents) are sent, one a step."""

    def body(link, step):
        correction, step_key = step
        link = deliver(link, faults, correction, step_key)
        return link, link.applied

    return jax.lax.scan(body, start, (corrections, jax.random.split(key, corrections.shape[0])))[1]


@FEW
@given(st.lists(st.integers(0, MAX_CORRECTION_DELAY), min_size=N_AGENTS, max_size=N_AGENTS),
       st.lists(unit_floats, min_size=6 * N_AGENTS, max_size=6 * N_AGENTS), st.integers(0, 2**31 - 1))  # fmt: skip
def test_a_delay_of_d_steps_applies_the_correction_sent_d_steps_earlier(delays, values, seed):
    sent = jnp.asarray(values, jnp.float32).reshape(6, N_AGENTS)
    faults = LinkFaults.none(N_AGENTS).replace(correction_delay=jnp.asarray(delays, jnp.int32))
    applied = np.asarray(_applied(faults, sent, jax.random.key(seed), LinkState.idle(N_AGENTS, jnp.float32)))
    for agent, d in enumerate(delays):
        expected = np.concatenate([np.zeros(d, np.float32), np.asarray(sent)[: 6 - d, agent]])  # none before arrival
        np.testing.assert_array_equal(applied[:, agent], expected)


@FEW
@given(st.lists(unit_floats, min_size=6 * N_AGENTS, max_size=6 * N_AGENTS), unit_floats, st.integers(0, 2**31 - 1))
def test_a_drop_probability_of_0_never_drops_and_of_1_always_keeps_the_last(values, held, seed):
    sent = jnp.asarray(values, jnp.float32).reshape(6, N_AGENTS)
    start = LinkState.idle(N_AGENTS, jnp.float32).replace(applied=jnp.full(N_AGENTS, held, jnp.float32))
    never = LinkFaults.none(N_AGENTS)
    np.testing.assert_array_equal(_applied(never, sent, jax.random.key(seed), start), sent)
    always = never.replace(correction_drop_prob=jnp.ones(N_AGENTS))
    np.testing.assert_array_equal(_applied(always, sent, jax.random.key(seed), start), np.full((6, N_AGENTS), held))


# --- the meters (jaxmg.env.meters) ---

_read = jax.jit(read_meters, static_argnames=("integration_step_s", "hold"))
_noise = jax.jit(meter_noise)
REAL = jnp.asarray(np.arange(BUSES)[None, :] < np.array([[3], [2], [1]]))  # agents of 3, 2 and 1 real buses


@FEW
@given(ratios, st.integers(0, 2**31 - 1))
def test_zero_noise_and_no_fault_leave_the_readings_unchanged(values, seed):
    ratio, previous = _readings(values), jnp.full((N_AGENTS, BUSES, 3), 0.5)
    healthy = MeterFaults.none(N_AGENTS)
    key = jax.random.key(seed)
    np.testing.assert_array_equal(ratio + _noise(healthy, key, ratio), ratio)
    np.testing.assert_array_equal(_read(healthy, ratio, previous, key, jnp.float32(9.0), 0.02, REAL, hold=True), ratio)


@FEW
@given(ratios, st.integers(0, 2**31 - 1), st.floats(2**-10, 2**-7, width=32))
def test_a_dropped_out_or_stuck_meter_holds_the_previous_reading_and_padding_reads_the_truth(values, seed, noise):
    ratio, previous = _readings(values), jnp.full((N_AGENTS, BUSES, 3), 0.5)
    key, real = jax.random.key(seed), np.asarray(REAL)[..., None]
    noisy = MeterFaults.none(N_AGENTS).replace(noise_std=jnp.full(N_AGENTS, noise))
    dropped = _read(
        noisy.replace(dropout_prob=jnp.ones(N_AGENTS)), ratio, previous, key, jnp.float32(1.0), 0.02, REAL, hold=True
    )
    np.testing.assert_array_equal(dropped, np.where(real, 0.5, ratio))
    stuck = noisy.replace(stuck_start_s=jnp.full(N_AGENTS, 0.5))
    after = _read(stuck, ratio, previous, key, jnp.float32(1.0), 0.02, REAL, hold=True)
    np.testing.assert_array_equal(after, np.where(real, 0.5, ratio))
    first = np.asarray(_read(stuck, ratio, previous, key, jnp.float32(1.0), 0.02, REAL, hold=False))
    real = np.broadcast_to(real, ratio.shape)
    assert np.all(first[real] != 0.5)  # the first reading of an episode has nothing to hold
    np.testing.assert_array_equal(first[~real], np.asarray(ratio)[~real])


# --- the observation history (jaxmg.env.history) ---


@FEW
@given(st.lists(ratios, min_size=4, max_size=4), st.integers(1, 4))
def test_the_history_s_newest_slot_is_the_current_reading_and_the_rest_move_back(readings, length):
    history = start_history(_readings(readings[0]), length)
    for values in readings[1:]:
        before, reading = history, _readings(values)
        history = push(history, reading)
        np.testing.assert_array_equal(history.newest, reading)
        np.testing.assert_array_equal(history.readings[:, 1:], before.readings[:, : length - 1])
    assert history.flat().shape == (N_AGENTS, length * BUSES * 3)


# --- the owners' alarm (jaxmg.env.arming) and the action (jaxmg.env.actions) ---


@FEW
@given(st.lists(ratios, min_size=3, max_size=3), st.lists(unit_floats, min_size=N_AGENTS, max_size=N_AGENTS))
def test_an_unarmed_owner_sends_nothing_and_an_armed_one_stays_armed(readings, values):
    correction = jnp.asarray(values, jnp.float32)
    alarm = AlarmState.initial(N_AGENTS, BUSES, 0.004, jnp.float32)
    np.testing.assert_array_equal(silenced(alarm, correction), np.zeros(N_AGENTS))
    for reading in readings:
        was = np.asarray(alarm.armed)
        alarm = sound_alarm(alarm, _readings(reading), 0.004, 0.5)
        assert np.all(np.asarray(alarm.armed)[was])
        np.testing.assert_array_equal(silenced(alarm, correction), np.where(alarm.armed, correction, 0.0))
    assert AlarmState.initial(N_AGENTS, BUSES, 0.0, jnp.float32).armed.all()  # level 0: always armed


@FEW
@given(st.lists(st.one_of(unit_floats, st.sampled_from([np.nan, np.inf, -np.inf, 3.0])), min_size=3, max_size=3),
       st.lists(unit_floats, min_size=3, max_size=3), st.floats(2**-7, 1.0, width=32))  # fmt: skip
def test_a_non_finite_action_sends_no_change_and_an_increment_bounds_each_step(values, previous, increment):
    valid, action = finite_action(jnp.asarray(values, jnp.float32))
    assert bool(valid) == bool(np.all(np.isfinite(values)))
    np.testing.assert_array_equal(action, np.where(np.isfinite(values), np.clip(values, -1.0, 1.0), 0.0))
    previous = jnp.asarray(previous, jnp.float32)
    moved = sent_correction(previous, action, "incremental", increment)
    assert np.all(np.abs(np.asarray(moved - previous)) <= increment * (1 + 1e-6)) and np.all(np.abs(moved) <= 1.0)
    np.testing.assert_array_equal(sent_correction(previous, action, "absolute", increment), action)
