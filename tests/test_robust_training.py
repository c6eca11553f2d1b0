"""Robust training's parts, each against what it must do: the training distribution (attack families from training
seeds, per-episode fault ranges), incremental actions, observation history, band scaling, the tracking reward and
the actor that does not see its correction."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.env.environment import make
from jaxmg.env.events import load_benign_families
from jaxmg.env.training import load_training_distribution
from jaxmg.errors import DataError
from jaxmg.grid.case import load_case
from jaxmg.rl.normalization import normalize
from jaxmg.rl.trainer import PRESETS, TrainConfig, make_trainer


@pytest.fixture(scope="module")
def case():
    return load_case("ieee123_3mg")


@pytest.fixture(scope="module")
def made(case):
    """The case's own environment, built once for the module (``make`` is immutable)."""
    return make(case)


@pytest.fixture(scope="module")
def robust(case):
    """A small trainer of the robust preset and its case's parameters."""
    small = {**PRESETS["robust"], "n_envs": 2, "total_env_steps": 2, "buffer_size": 16}
    return make_trainer(case, TrainConfig(**small))


def test_training_families_come_from_training_seeds_and_follow_the_pool(case, made):
    env, params = made
    training = load_training_distribution(case, env.config)
    test_seeds = {f.attacks.seed for f in env.config.test_families} | {env.config.test_attacks.seed}
    assert training.families and not {f.attacks.seed for f in training.families} & test_seeds
    table = training.scenarios(params.scenarios)
    n_pool = len(params.scenarios.dv)
    n_attacks = n_pool + sum(f.cases for f in training.families)
    assert table.dv.shape[0] == n_attacks + training.events.unattacked_rows(n_attacks)
    np.testing.assert_array_equal(np.asarray(table.dv[:n_pool]), np.asarray(params.scenarios.dv))
    persistent = next(f for f in training.families if f.name == "persistent")
    low, high = persistent.attacks.dv_magnitude
    rows = np.abs(np.asarray(table.dv[n_pool : n_pool + persistent.cases])).max(axis=1)
    assert low <= rows.min() and rows.max() <= high


def test_training_events_leave_their_share_unattacked_and_draw_events_from_their_own_seed(case, made, robust):
    env, params = made
    training = load_training_distribution(case, env.config)
    events = training.events
    benign_test_seeds = {f.events.seed for f in load_benign_families(case)}
    assert events is not None and events.events.seed not in benign_test_seeds
    trained = training.params(params)
    start = np.asarray(trained.scenarios.start_s)
    attacked = np.asarray(trained.scenarios.attacked)
    never = ~np.any(attacked & np.isfinite(start), axis=1)
    assert abs(never.mean() - events.no_attack_fraction) < 1e-3
    assert not never[: len(training.scenarios(params.scenarios)) - events.unattacked_rows(len(never))].any()
    load_start = np.asarray(trained.events.load_start_s)
    with_event = np.isfinite(load_start)
    assert abs(with_event.mean() - events.event_fraction) < 1e-3
    load, gfl = np.abs(np.asarray(trained.events.load_step)), np.abs(np.asarray(trained.events.gfl_step))
    assert load.max() <= events.events.load_step[1] and gfl.max() <= events.events.gfl_step[1]
    assert np.all(load[~with_event] == 0) and np.all(gfl[~with_event] == 0)
    # An unattacked training episode charges every correction: its reward is the invalid-action penalty.
    trainer, base = robust
    env, params = trainer.env, trainer.training_params(base)
    row = int(np.flatnonzero(never)[0])
    _, state = env.reset_to(params.scenarios.take(row), params, jax.random.key(0), params.events.take(0))
    _, _, reward, _, _, info = env.step_env(state, jnp.full((env.n_agents,), 0.4), params)
    correction = np.asarray(info["action"]) * float(params.v_correction_scale)
    assert not bool(info["attacked"])
    np.testing.assert_allclose(np.asarray(reward), -float(params.invalid_action_weight) * np.abs(correction), rtol=1e-6)


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ("seed = 1007", "seed = 20261240", "training_events.seed"),
        ("seed = 1007", "seed = 1001", "training_events.seed"),
        ("no_attack_fraction = 0.2", "no_attack_fraction = 1.0", "training_events.no_attack_fraction"),
        ("event_fraction = 0.33", "event_fraction = 0", "training_events.event_fraction"),
        ("cases = 1024\nno_attack", "cases = 0\nno_attack", "training_events.cases"),
        (
            "load_step = [0.0, 0.15]\nload_start_s = [0.3",
            "load_step = [0.0, 1.5]\nload_start_s = [0.3",
            "training_events.load_step",
        ),
    ],
)
def test_a_bad_training_events_table_names_its_field(edited_case, old, new, field):
    copied = edited_case(old, new, 1)
    env, _ = make(copied)
    with pytest.raises(DataError, match=field.replace(".", r"\.")):
        load_training_distribution(copied, env.config)


def test_fault_ranges_draw_inside_their_ranges_with_the_clean_share(case, made):
    env, _ = made
    faults = load_training_distribution(case, env.config).faults
    ranges = dict(faults.ranges)
    drawn = jax.vmap(lambda k: faults.sample(k, env.n_agents))(jax.random.split(jax.random.key(0), 4000))
    noise, link = np.asarray(drawn.meters.noise_std), drawn.link
    clean = (noise == 0) & (np.asarray(link.correction_delay) == 0) & (np.asarray(link.correction_drop_prob) == 0)
    assert abs(clean.mean() - faults.clean_fraction) < 0.03
    assert noise.max() <= ranges["noise_std"][1] and noise.min() >= 0.0
    delays = np.asarray(link.correction_delay)[~clean]
    assert set(np.unique(delays)) == set(
        range(int(ranges["correction_delay"][0]), int(ranges["correction_delay"][1]) + 1)
    )
    assert np.all(np.isinf(np.asarray(drawn.meters.stuck_start_s)))  # left out of the ranges: never on


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ("noise_std = [0.0, 0.006]", "noise_std = [0.01, 0.001]", "training_faults.noise_std"),
        ("correction_delay = [1, 2]", "correction_delay = [0, 9]", "training_faults.correction_delay"),
        ("clean_fraction = 0.3", "clean_fraction = 0.3\nstuck_start_s = [0, 1]", "training_faults.stuck_start_s"),
        ("clean_fraction = 0.3", "clean_fraction = 1.5", "training_faults.clean_fraction"),
    ],
)
def test_a_bad_fault_range_names_its_field(edited_case, old, new, field):
    copied = edited_case(old, new)
    env, _ = make(copied)
    with pytest.raises(DataError, match=field.replace(".", r"\.")):
        load_training_distribution(copied, env.config)


def test_incremental_actions_move_the_correction_by_the_increment(case):
    env, params = make(case, action_mode="incremental")
    increment = env.config.action_increment
    _, state = env.reset_to(params.scenarios.take(0), params)
    corrections = []
    for action in ([1.0, -0.5, 0.0], [1.0, -1.0, 0.2], [1.0, 1.0, 0.0]):
        _, state, _, _, _, info = env.step_env(state, jnp.asarray(action), params)
        corrections.append(np.asarray(info["applied_correction"]) / float(params.v_correction_scale))
    expected = np.cumsum([[1.0, -0.5, 0.0], [1.0, -1.0, 0.2], [1.0, 1.0, 0.0]], axis=0) * increment
    np.testing.assert_allclose(corrections, np.clip(expected, -1.0, 1.0), atol=1e-6)


def test_an_observation_holds_the_last_readings_newest_first(case):
    env, params = make(case, observation_history=3)
    width = env.observed_phases_per_agent
    assert env.observation_size == 3 * width + 1 and env.observation_mask.shape == (3, env.observation_size)
    obs0, state = env.reset_to(params.scenarios.take(1), params)
    first = np.asarray(obs0[:, :width])
    np.testing.assert_array_equal(np.asarray(obs0[:, width : 2 * width]), first)  # before t = 0: the first reading
    readings = [first]
    for _ in range(4):
        obs, state, *_ = env.step_env(state, jnp.zeros(env.n_agents), params)
        readings.insert(0, np.asarray(obs[:, :width]))
        np.testing.assert_array_equal(np.asarray(obs[:, width : 2 * width]), readings[1])
        oldest = readings[min(2, len(readings) - 1)]  # before the first reading: the first reading
        np.testing.assert_array_equal(np.asarray(obs[:, 2 * width : 3 * width]), oldest)


def test_band_scaling_reads_deviations_in_units_of_the_band(robust):
    trainer, params = robust
    env = trainer.env
    stats = trainer.initial_stats((env.n_agents, env.observation_size), params)  # what init starts from
    width = env.observed_voltage_width
    obs = jnp.concatenate([jnp.full((1, 3, width), 1.005), jnp.full((1, 3, 1), 0.4)], axis=-1)
    scaled = np.asarray(normalize(stats, obs))
    np.testing.assert_allclose(scaled[..., :width], 0.5, rtol=1e-3)  # 0.5 % off is half the band
    np.testing.assert_allclose(scaled[..., width], 0.4, rtol=1e-6)


def test_the_tracking_reward_charges_deviations_inside_the_band_after_the_attack_only(made):
    env, params = made
    voltage = params.v_steady * 1.005  # inside the +-1 % band
    action = jnp.zeros(env.n_agents)
    paper = env.reward(voltage, action, jnp.asarray(True), params)
    np.testing.assert_array_equal(np.asarray(paper), 0.0)
    tracking = env.reward(voltage, action, jnp.asarray(True), params.replace(tracking_weight=jnp.float32(10.0)))
    deviation = np.asarray(voltage - params.v_steady)
    expected = -10.0 * np.sqrt((deviation**2).sum(-1)).sum(-1)
    np.testing.assert_allclose(np.asarray(tracking), expected, rtol=1e-5)
    before = env.reward(voltage, action, jnp.asarray(False), params.replace(tracking_weight=jnp.float32(10.0)))
    np.testing.assert_array_equal(np.asarray(before), 0.0)


def test_the_actor_without_its_correction_ignores_it_and_the_critic_does_not(robust):
    trainer, params = robust
    env = trainer.env
    # The learners and the statistics as init makes them, without its environments.
    agents = jax.vmap(trainer.sac.init)(jax.random.split(jax.random.key(1), trainer.n_learners))
    stats = trainer.initial_stats((env.n_agents, env.observation_size), params)
    obs = 1.0 + 0.004 * jax.random.normal(jax.random.key(2), (4, 3, env.observation_size))
    moved = obs.at[..., -1].set(0.7)
    act = trainer.policy_action(agents, stats, obs, jax.random.key(0), True)
    np.testing.assert_array_equal(
        np.asarray(act), np.asarray(trainer.policy_action(agents, stats, moved, jax.random.key(0), True))
    )
    agent = jax.tree_util.tree_map(lambda leaf: leaf[0], agents)
    q = trainer.sac.critic_net.apply(agent.critic, obs[:, 0], act[:, :1])
    q_moved = trainer.sac.critic_net.apply(agent.critic, moved[:, 0], act[:, :1])
    assert not np.allclose(np.asarray(q), np.asarray(q_moved))


def test_the_paper_preset_keeps_the_papers_environment(case):
    trainer, _ = make_trainer(case, TrainConfig(**{**PRESETS["paper"], "n_envs": 2, "total_env_steps": 2}))
    assert trainer.env.config.action_mode == "absolute" and trainer.actor_mask is None and trainer.training is None
    assert TrainConfig() == TrainConfig(**PRESETS["paper"])


@pytest.mark.slow
def test_adversarial_training_penalises_the_actions_change_under_the_worst_false_data_within_its_radius(case):
    config = TrainConfig(
        **{**PRESETS["robust"], "n_envs": 2, "total_env_steps": 2, "buffer_size": 16, "adversarial_sensor_pu": 0.002}
    )
    trainer, params = make_trainer(case, config)
    radius = np.asarray(trainer.smoothness_radius)
    width = trainer.env.observed_voltage_width
    np.testing.assert_allclose(radius[:width], 0.2)  # 0.2 % in units of the 1 % band
    assert radius[width:].tolist() == [0.0]  # the owner's own correction is never falsified
    sac = trainer.sac
    state = trainer.init(jax.random.key(1), params)
    actor = jax.tree_util.tree_map(lambda leaf: leaf[0], state.agents).actor
    obs = 0.5 * jax.random.normal(jax.random.key(2), (64, trainer.env.observation_size))
    penalty = float(sac.sensitivity(actor, obs, jax.random.key(3)))
    # The PGD perturbation hurts more than a random one of the same radius, and it stays inside the radius.
    random = jnp.asarray(radius) * jax.random.uniform(jax.random.key(4), obs.shape, minval=-1.0, maxval=1.0)
    mean = lambda o: jnp.tanh(sac.actor_net.apply(actor, sac.actor_obs(o))[0])  # noqa: E731
    random_gap = float(jnp.mean(jnp.sum((mean(obs + random) - mean(obs)) ** 2, axis=-1)))
    assert penalty > random_gap > 0.0
    # Minimising the penalty alone makes the actor insensitive inside the radius.
    step = jax.jit(jax.grad(lambda a, k: sac.sensitivity(a, obs, k)))
    for k in range(30):
        actor = jax.tree_util.tree_map(lambda p, g: p - 0.5 * g, actor, step(actor, jax.random.key(10 + k)))
    assert float(sac.sensitivity(actor, obs, jax.random.key(3))) < 0.2 * penalty
    off = make_trainer(case, dataclasses.replace(config, adversarial_sensor_pu=0.0))[0]
    assert off.smoothness_radius is None and off.sac.smoothness_radius is None
    with pytest.raises(ValueError, match="observation_scaling 'band'"):
        dataclasses.replace(config, observation_scaling="running")
