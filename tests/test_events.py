"""Benign events: the load level and the GFLs' output as inputs of the dynamics, the event rule, the
environment's draw of an event, the TOML families and the suite's unnecessary-action rate."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evaluate import benchmark
from jaxmg.dynamics.model import SetPoints, advance
from jaxmg.env.attacks import scenarios, set_point_offsets
from jaxmg.env.controllers import integral_controller, no_control
from jaxmg.env.events import (
    BenignEvent,
    event_inputs,
    event_inputs_numpy,
    events,
    load_benign_families,
    never_attacked,
    parse_benign_families,
)
from jaxmg.env.rollout import run_episode
from jaxmg.errors import DataError
from jaxmg.grid import powerflow as pf
from jaxmg.grid.network import build_network
from jaxmg.grid.steady_state import solve_islanded
from jaxmg.runs import suite

GFL_NUMBERS = (2, 3, 5, 6, 8, 9)


def _scaled_case(case, load: float = 1.0, gfl: tuple[int, float] | None = None):
    """The case's own data with its loads at ``load`` times their level and GFL ``gfl[0]``'s set-points times
    ``gfl[1]``: the reference the dynamics' inputs must agree with, built through ``case.toml``'s load scale
    and ``inverters.csv``'s set-points, not through :class:`SetPoints`. The constant-impedance loads are
    divided by ``load`` to keep them (the dynamics' ``load_scale`` leaves them in the admittances)."""
    loads = tuple(
        dataclasses.replace(ld, kw=tuple(k / load for k in ld.kw), kvar=tuple(k / load for k in ld.kvar))
        if ld.kind == "Z"
        else ld
        for ld in case.feeder.loads
    )
    inverters = tuple(
        dataclasses.replace(inv, p_set_kw=inv.p_set_kw * gfl[1], q_set_kvar=inv.q_set_kvar * gfl[1])
        if gfl is not None and inv.number == gfl[0]
        else inv
        for inv in case.inverters
    )
    feeder = dataclasses.replace(case.feeder, loads=loads)
    return dataclasses.replace(case, load_scale=case.load_scale * load, feeder=feeder, inverters=inverters)


def _droop_voltages(case, env):
    """Newton's droop steady state of ``case``, at every agent's inverter terminals, and its frequency."""
    network = build_network(case)
    steady = solve_islanded(case, network)
    with jax.enable_x64(True):
        node = np.asarray(pf.magnitude(pf.node_voltages(network.astype(jnp.float64), steady.inputs, steady.solution)))
    info = network.info
    voltages = [
        [[node[info.index(case.inverters[k].node, p)] for p in "ABC"] for k in agent] for agent in env.agent_inverters
    ]
    return np.array(voltages), steady.frequency_pu


@pytest.mark.slow  # in the slow tier to keep the README's test command in budget
def test_load_and_gfl_steps_settle_at_the_droop_steady_state_of_the_scaled_case(env_and_params, islanded_case):
    """+10 % and -15 % of the load, and GFL 5 at 60 % of its set-points, from 0.5 s, no control: after 3.5 s
    (22 time constants of the slowest mode) the observed voltages sit where Newton's method on the droop
    equations of the rescaled case data puts them. The dynamics' balanced current-source GFLs differ from
    the PQ steady state by ~2e-4 pu (tests/test_dynamics.py), so the change the step causes is compared too:
    it agrees to 5e-5 pu out of 1.6e-3 to 6.7e-3 pu."""
    env, params = env_and_params
    steps = [(1.10, None), (0.85, None), (1.0, (5, 0.6))]
    table = events(
        load_step=[s - 1.0 for s, _ in steps],
        load_start_s=[0.5] * 3,
        gfl_index=[0 if g is None else GFL_NUMBERS.index(g[0]) for _, g in steps],
        gfl_step=[0.0 if g is None else g[1] - 1.0 for _, g in steps],
        gfl_start_s=[0.5] * 3,
    )
    policy, carry = no_control(env)
    trajectory = jax.jit(jax.vmap(lambda a, e: run_episode(env, params, a, policy, carry, event=e)))(
        never_attacked(3, 3), table
    )
    assert bool(jnp.all(trajectory.converged))
    nominal, _ = _droop_voltages(_scaled_case(islanded_case), env)
    v_steady = np.asarray(params.v_steady)
    for k, (load, gfl) in enumerate(steps):
        expected, frequency = _droop_voltages(_scaled_case(islanded_case, load, gfl), env)
        settled = np.asarray(trajectory.voltage[k, -1])
        np.testing.assert_allclose(settled, expected, atol=5e-4)
        change, expected_change = settled - v_steady, expected - nominal
        assert np.abs(expected_change).max() > 1e-3  # the step moves the voltages: the comparison means something
        np.testing.assert_allclose(change, expected_change, atol=5e-5)
        np.testing.assert_allclose(np.asarray(trajectory.frequency[k, -1]), frequency, atol=1e-6)


@pytest.mark.slow  # in the slow tier to keep the README's test command in budget
def test_the_rescaled_case_is_the_load_opendss_sees():
    """The reference of the test above, cross-checked: OpenDSS solves the rescaled case (loads +10 %, the
    exported DSS model from the case data) with the JAX droop EMFs, node-phase by node-phase."""
    pytest.importorskip("dss")
    from jaxmg.grid.case import load_case
    from validate.opendss.crosscheck import compare

    comparison = compare(_scaled_case(load_case("ieee123_3mg"), 1.1), x64=True)
    assert np.abs(comparison.v_jax - comparison.v_dss).max() < 1e-6


def test_unit_scales_reproduce_the_set_points_without_them_bit_for_bit(env_and_params):
    """Explicit ``load_scale = 1`` and ``gfl_scale = 1`` give exactly the numbers of ``SetPoints(v_set, p_set)``
    (what every caller wrote before the inputs existed), through an interval with a Vset jump."""
    _, params = env_and_params
    model = params.model
    nominal = model.nominal_set_points()
    v_set = jnp.broadcast_to(nominal.v_set, (5, model.n_gfm)).at[2:, 1].add(-0.05)
    p_set = jnp.broadcast_to(nominal.p_set, (5, model.n_gfm))
    plain = SetPoints(v_set=v_set, p_set=p_set)
    ones = SetPoints(v_set=v_set, p_set=p_set, load_scale=jnp.ones(5), gfl_scale=jnp.ones((5, 6)))
    run = jax.jit(lambda sp: advance(model, model.steady_state, model.steady_outputs, model.steady_warm, sp))
    for a, b in zip(jax.tree_util.tree_leaves(run(plain)), jax.tree_util.tree_leaves(run(ones)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_no_event_leaves_an_attacked_episode_unchanged_to_the_bit(env_and_params):
    env, params = env_and_params
    policy, carry = integral_controller(env, params)
    attack = params.scenarios.take(0)
    run = jax.jit(lambda e: run_episode(env, params, attack, policy, carry, event=e))
    default = jax.jit(lambda: run_episode(env, params, attack, policy, carry))()
    for a, b in zip(
        jax.tree_util.tree_leaves(default), jax.tree_util.tree_leaves(run(BenignEvent.none())), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_an_event_switches_at_the_integration_step_nearest_its_instant():
    """dt 20 ms: a step at 0.509 s is on from the step starting at 0.50 s, one at 0.511 s from 0.52 s (the
    attacks' half-step rule, through their own function); the values are 1 + step exactly."""
    dt = 0.02
    time = jnp.arange(40) * dt
    event = events(load_step=[0.1], load_start_s=[0.509], gfl_index=[4], gfl_step=[-0.3], gfl_start_s=[0.511]).take(0)
    load, gfl = event_inputs(event, time, dt, 6)
    assert load.shape == (40,) and gfl.shape == (40, 6)
    np.testing.assert_array_equal(np.asarray(load), np.where(np.arange(40) >= 25, np.float32(1.1), 1.0))
    expected = np.ones((40, 6), np.float32)
    expected[26:, 4] = np.float32(1.0) + np.float32(-0.3)
    np.testing.assert_array_equal(np.asarray(gfl), expected)
    # The same on-steps as an attack with the same instant.
    attack = scenarios(gfm_index=[0], dv=[1.0], dp=[0.0], start_s=[0.509], duration_s=[np.inf], n_gfm=1).take(0)
    np.testing.assert_array_equal(np.asarray(set_point_offsets(attack, time, dt, 1)[0][:, 0]) > 0, load > 1)
    # No event: exactly 1 everywhere.
    load, gfl = event_inputs(BenignEvent.none(), time, dt, 6)
    assert np.all(np.asarray(load) == 1.0) and np.all(np.asarray(gfl) == 1.0)


def test_the_numpy_twin_is_bit_equal_on_the_20ms_and_1ms_grids():
    rng = np.random.default_rng(5)
    n = 300
    half = rng.integers(0, 200, n) * 0.02 + rng.choice([0.0, 0.01, 0.001], n)  # whole-, half-step, 1 ms instants
    table = events(
        load_step=rng.uniform(-0.2, 0.2, n),
        load_start_s=np.where(rng.random(n) < 0.5, half, rng.uniform(0, 4, n)),
        gfl_index=rng.integers(0, 6, n),
        gfl_step=rng.uniform(-0.5, 0.5, n),
        gfl_start_s=np.where(rng.random(n) < 0.5, half, rng.uniform(0, 4, n)),
    )
    for step in (0.02, 0.001):
        time = (np.arange(round(4.0 / step)) * step).astype(np.float32)
        both = jax.jit(jax.vmap(lambda e, t=time, s=step: event_inputs(e, t, 0.02, 6)))(table)
        for k in range(n):
            row = jax.tree_util.tree_map(lambda leaf, k=k: np.asarray(leaf)[k], table)
            twin = event_inputs_numpy(row, time, 0.02, 6)
            np.testing.assert_array_equal(np.asarray(both[0][k]), twin[0])
            np.testing.assert_array_equal(np.asarray(both[1][k]), twin[1])


@pytest.mark.slow  # in the slow tier, to keep the README's test command in budget
def test_reset_draws_the_event_on_a_stream_of_its_own(env_and_params):
    """With a table of events, ``reset`` draws the same attack and fault key as with none (the existing streams
    are untouched), and every row of the table turns up; the event then drives the episode's set-points."""
    env, params = env_and_params
    table = events(
        load_step=[0.1, -0.1, 0.0],
        load_start_s=[0.5] * 3,
        gfl_index=[0, 1, 2],
        gfl_step=[0, 0, 0.4],
        gfl_start_s=[1.0] * 3,
    )
    with_events = params.replace(events=table)
    keys = jax.random.split(jax.random.key(3), 64)
    _, plain = jax.vmap(lambda k: env.reset(k, params))(keys)
    _, drawn = jax.vmap(lambda k: env.reset(k, with_events))(keys)
    np.testing.assert_array_equal(np.asarray(plain.scenario.start_s), np.asarray(drawn.scenario.start_s))
    np.testing.assert_array_equal(jax.random.key_data(plain.key), jax.random.key_data(drawn.key))
    assert set(np.asarray(drawn.event.gfl_index).tolist()) == {0, 1, 2}
    assert np.all(np.isinf(np.asarray(plain.event.load_start_s)))
    # The drawn event reaches the physics: step 6 of the episode (0.5-0.6 s) sees the +10 % load.
    state = jax.tree_util.tree_map(lambda leaf: leaf[int(np.argmax(np.asarray(drawn.event.gfl_index) == 0))], drawn)
    points = env.set_points(state.replace(time_step=jnp.int32(5)), jnp.zeros(3), with_events)
    np.testing.assert_array_equal(np.asarray(points.load_scale), np.full(5, np.float32(1.1)))


def test_a_benign_episode_charges_every_correction(env_and_params):
    """No attack ever starts: each step's reward is ``-c |u|`` per agent, also when the load step moves the
    voltages (an integral controller reacts to it)."""
    env, params = env_and_params
    event = events(load_step=[0.12], load_start_s=[0.5], gfl_index=[0], gfl_step=[0.0], gfl_start_s=[0.0]).take(0)
    policy, carry = integral_controller(env, params, gain=1.5)
    trajectory = jax.jit(lambda: run_episode(env, params, never_attacked(1, 3).take(0), policy, carry, event=event))()
    assert not np.any(np.asarray(trajectory.attacked))
    correction = np.asarray(trajectory.action) * float(params.v_correction_scale)
    assert np.abs(correction).max() > 1e-3  # it does react
    np.testing.assert_allclose(
        np.asarray(trajectory.reward), -float(params.invalid_action_weight) * np.abs(correction), rtol=1e-5
    )


def test_the_shipped_benign_families_and_their_draws(islanded_case):
    families = {f.name: f for f in load_benign_families(islanded_case)}
    assert set(families) >= {"load_step", "gfl_step"}
    seeds = [f.events.seed for f in families.values()]
    assert len(set(seeds)) == len(seeds) and min(seeds) >= 20261240 and all(f.cases == 200 for f in families.values())
    load = families["load_step"].events.sample(200)
    magnitude = np.abs(np.asarray(load.load_step))
    assert magnitude.min() >= 0.05 and magnitude.max() <= 0.15 and np.all(np.asarray(load.gfl_step) == 0)
    assert (np.asarray(load.load_step) > 0).any() and (np.asarray(load.load_step) < 0).any()
    start = np.asarray(load.load_start_s)
    assert start.min() >= 0.5 and start.max() <= 2.5
    np.testing.assert_array_equal(np.asarray(families["load_step"].events.sample(200).load_step), load.load_step)
    gfl = families["gfl_step"].events.sample(200)
    assert set(np.asarray(gfl.gfl_index).tolist()) == set(range(6)) and np.all(np.asarray(gfl.load_step) == 0)
    assert np.abs(np.asarray(gfl.gfl_step)).min() >= 0.2 and np.abs(np.asarray(gfl.gfl_step)).max() <= 0.5


@pytest.mark.parametrize(
    ("table", "field", "value"),
    [
        ({"x": {"cases": 3, "load_step": [0.1, 0.2]}}, "benign_families.x.seed", None),
        ({"x": {"seed": 1, "cases": 0}}, "benign_families.x.cases", 0),
        ({"x": {"seed": 1, "cases": 2, "load_step": [0.2, 0.1]}}, "benign_families.x.load_step", [0.2, 0.1]),
        ({"x": {"seed": 1, "cases": 2, "gfl_step": [0.5, 1.2]}}, "benign_families.x.gfl_step", [0.5, 1.2]),
        ({"x": {"seed": 1, "cases": 2, "gfls": [4]}}, "benign_families.x.gfls", 4),
        ({"x": {"seed": 1, "cases": 2, "load_stp": [0, 0]}}, "benign_families.x.load_stp", [0, 0]),
        ({"x": {"seed": 1, "cases": 2}, "y": {"seed": 1, "cases": 2}}, "benign_families.y.seed", 1),
    ],
)
def test_a_bad_benign_family_is_one_line_naming_file_field_and_value(table, field, value):
    path = Path("case/environment.toml")
    with pytest.raises(DataError) as error:
        parse_benign_families({"benign_families": table}, GFL_NUMBERS, path)
    assert (error.value.field, error.value.value) == (field, value)
    message = str(error.value)
    assert "\n" not in message and str(path) in message and field in message and repr(value) in message


@pytest.mark.slow
def test_the_suite_counts_unnecessary_actions(env_and_params):
    """Four benign episodes (+-12 % load, +-40 % of GFL 5): no control never acts (rate 0, reward 0); the
    integral controller corrects every one of them by more than the threshold, and pays for it."""
    env, params = env_and_params
    table = events(
        load_step=[0.12, -0.12, 0.0, 0.0],
        load_start_s=[1.0] * 4,
        gfl_index=[2] * 4,
        gfl_step=[0.0, 0.0, 0.4, -0.4],
        gfl_start_s=[1.0] * 4,
    )
    controllers = {"none": no_control(env), "integral": integral_controller(env, params, gain=1.5)}
    rows = {
        name: suite.benign_metrics(params, suite.benign_rollouts(env, params, table, *c))
        for name, c in controllers.items()
    }
    assert rows["none"] == {
        "unnecessary_action_rate": 0.0,
        "mean_abs_correction_pu": 0.0,
        "mean_reward": 0.0,
        "outside_band_rate": 0.0,
        "converged": True,
    }
    integral = rows["integral"]
    assert integral["unnecessary_action_rate"] == 1.0 and integral["converged"]
    assert 1e-4 < integral["mean_abs_correction_pu"] < 0.01
    # Every step's reward is -c |u| summed over agents: the mean reward is -c T n_agents mean |u|.
    expected = -float(params.invalid_action_weight) * env.config.episode_steps * env.n_agents
    assert integral["mean_reward"] == pytest.approx(expected * integral["mean_abs_correction_pu"], rel=1e-5)
    markdown = benchmark.benign_markdown({"family": rows})
    assert "| family | 0.0% act" in markdown and "100.0% act" in markdown
