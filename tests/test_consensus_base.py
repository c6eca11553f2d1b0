"""The owners' consensus base controller under their learned increments (``--consensus-base-gain``,
``--consensus-base-coupling``; ``jaxmg.env.actions.ConsensusBase``): with no learned action the owners act as the
consensus controller does, a learned increment moves the correction the base has moved, what cannot carry it
refuses it in one line (the owners' policy files for GridLAB-D carry it: tests/test_gridlabd.py)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.env.actions import ConsensusBase, consensus_update, residual_increment
from jaxmg.env.attacks import scenarios
from jaxmg.env.controllers import consensus_controller, microgrid_adjacency
from jaxmg.env.rollout import run_episode
from jaxmg.rl.options import ConfigError
from jaxmg.rl.trainer import PRESETS, TrainConfig, make_trainer
from validate.cosim.owner_policy import OwnerController, OwnerPolicy, check_carried

K, C = 0.4, 0.1


@pytest.fixture(scope="module")
def based(islanded_case, env_and_params):
    """The default environment (always armed), in the incremental mode, with the base controller of K and C."""
    env, params = env_and_params
    adjacency = tuple(tuple(float(a) for a in row) for row in microgrid_adjacency(islanded_case, env))
    config = dataclasses.replace(
        env.config, action_mode="incremental", episode_steps=12, consensus_base=ConsensusBase(K, C, adjacency)
    )
    return dataclasses.replace(env, config=config), params, np.asarray(adjacency)


def test_with_no_learned_action_the_owners_are_the_consensus_controller(based):
    env, params, adjacency = based
    absolute = dataclasses.replace(
        env, config=dataclasses.replace(env.config, consensus_base=None, action_mode="absolute")
    )
    attack = scenarios(gfm_index=[1], dv=[-0.12], dp=[0.0], start_s=[0.3], duration_s=[100.0]).take(0)
    zero = (lambda obs, carry: (jnp.zeros(env.n_agents, obs.dtype), carry), jnp.zeros(()))
    residual = jax.jit(lambda s: run_episode(env, params, s, *zero))(attack)
    policy, carry = consensus_controller(absolute, params, adjacency, error_gain=K, consensus_gain=C)
    reference = jax.jit(lambda s, c: run_episode(absolute, params, s, policy, c))(attack, carry)
    # The same rule (jaxmg.env.actions.consensus_update) on two paths, the env's state and the controller's
    # carry, which XLA fuses differently: equal to float32 rounding.
    for name in ("action", "reward", "voltage", "obs"):
        got, want = np.asarray(getattr(residual, name)), np.asarray(getattr(reference, name))
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6, err_msg=name)
    final = np.asarray(reference.action)[-1]
    assert final[1] > 0.5 and np.all(final[[0, 2]] > 0.05)  # the attacked owner corrects, its neighbours help


# A state before a step: the corrections each owner sent last and the interval before, and its GFM bus's error.
PREVIOUS, EARLIER, ERROR = np.array([0.5, -0.2, 0.0]), np.array([0.1, 0.3, -0.4]), np.array([0.01, 0.0, -0.003])


def _state_before_a_step(env, params):
    _, state = env.reset_to(
        scenarios(gfm_index=[0], dv=[0.0], dp=[0.0], start_s=[9.0], duration_s=[1.0]).take(0), params
    )
    dtype = state.previous_action.dtype
    newest = state.history.newest.at[:, 0].set(jnp.asarray(1.0 - ERROR, dtype)[:, None])  # GFM buses' readings
    sent = state.link.sent.at[:, 0].set(jnp.asarray(PREVIOUS, dtype)).at[:, 1].set(jnp.asarray(EARLIER, dtype))
    return state.replace(
        previous_action=jnp.asarray(PREVIOUS, dtype),
        history=state.history.replace(newest=newest),
        link=state.link.replace(sent=sent),
    )


def test_a_learned_increment_moves_the_correction_the_base_has_moved(based):
    env, params, adjacency = based
    state = _state_before_a_step(env, params)
    u, scale = PREVIOUS, float(params.v_correction_scale)
    expected = np.clip(u + K * ERROR / scale + C * (adjacency @ u - adjacency.sum(axis=1) * u), -1, 1)
    np.testing.assert_allclose(env.held_correction(state, params)[0], expected, rtol=1e-5, atol=1e-6)
    action = jnp.asarray([1.0, 0.0, -1.0], state.previous_action.dtype)
    sent = jax.jit(env.step_env)(state, action, params)[-1]["action"]
    increment = env.config.action_increment
    np.testing.assert_allclose(sent, np.clip(expected + increment * np.asarray(action), -1, 1), rtol=1e-5, atol=1e-6)


def test_inside_the_dead_band_only_the_base_moves_the_correction_in_jax_and_on_the_federate(based):
    env, params, _ = based
    state = _state_before_a_step(env, params)
    banded = dataclasses.replace(env.config.consensus_base, dead_band=0.005)  # |ERROR| 0.01 outside, 0 and 0.003 in
    env = dataclasses.replace(env, config=dataclasses.replace(env.config, consensus_base=banded))
    moved = np.asarray(env.held_correction(state, params)[0])
    action = jnp.asarray([1.0, 0.5, -1.0], state.previous_action.dtype)
    sent = np.asarray(jax.jit(env.step_env)(state, action, params)[-1]["action"])
    increment = env.config.action_increment
    np.testing.assert_allclose(
        sent, np.clip(moved + increment * np.array([1.0, 0.0, 0.0]), -1, 1), rtol=1e-5, atol=1e-6
    )
    np.testing.assert_array_equal(residual_increment(np.asarray(action), ERROR, 0.0), np.asarray(action))
    owner = OwnerPolicy(
        "MG", 0, (0,), (np.zeros((1, 2)),), (np.array([2.0, 0.0]),), np.zeros(1), np.ones(1), 0.06, False,
        action_increment=increment, base_error_gain=K, base_dead_band=0.005,
    )  # fmt: skip
    assert owner.correction(np.zeros(1), 0.2, base_error=0.003) == 0.2  # inside: the held correction alone
    assert owner.correction(np.zeros(1), 0.2, base_error=-0.01) == pytest.approx(0.2 + increment * np.tanh(2.0))


def test_an_owner_whose_gfm_reads_back_another_correction_integrates_at_the_readback_gain(based):
    env, params, adjacency = based
    state = _state_before_a_step(env, params)
    dtype = state.previous_action.dtype
    applied = jnp.asarray([EARLIER[0], PREVIOUS[1], PREVIOUS[2]], dtype)  # MG1's GFM still holds its older one
    state = state.replace(link=state.link.replace(applied=applied))
    u, scale = PREVIOUS, float(params.v_correction_scale)
    consensus = C * (adjacency @ u - adjacency.sum(axis=1) * u)
    prompt = np.clip(u + K * ERROR / scale + consensus, -1, 1)
    np.testing.assert_allclose(env.held_correction(state, params)[0], prompt, rtol=1e-5, atol=1e-6)  # without it
    reading_back = dataclasses.replace(env.config.consensus_base, readback_gain=0.2)
    env = dataclasses.replace(env, config=dataclasses.replace(env.config, consensus_base=reading_back))
    expected = np.clip(u + np.array([0.2, K, K]) * ERROR / scale + consensus, -1, 1)
    np.testing.assert_allclose(env.held_correction(state, params)[0], expected, rtol=1e-5, atol=1e-6)
    assert abs(expected[0] - prompt[0]) > 0.03  # MG1's error is large enough for the gain to show
    # MG1's federate, told by its GFM's readback that its own link is late, takes the same step.
    owner = OwnerPolicy(
        "MG1", 0, (0,), (np.zeros((1, 2)),), (np.zeros(2),), np.zeros(1), np.ones(1), scale, False,
        base_error_gain=K, base_coupling=C, base_neighbours=("MG2", "MG3"), base_neighbour_agents=(1, 2),
        base_weights=(float(adjacency[0, 1]), float(adjacency[0, 2])), base_readback_gain=0.2,
    )  # fmt: skip
    reading, neighbours = np.full(3, 1.0 - ERROR[0]), [PREVIOUS[1], PREVIOUS[2]]
    assert owner.held(reading, u[0], neighbours, own_link_late=True) == pytest.approx(expected[0], abs=1e-6)
    assert owner.held(reading, u[0], neighbours, own_link_late=False) == pytest.approx(prompt[0], abs=1e-6)


def test_over_a_faulty_link_a_lost_correction_drops_out_and_a_late_one_is_an_interval_older(based):
    from jaxmg.rl.messages import MessageChannel
    from jaxmg.runs.trained import on_message_links

    env, params, adjacency = based
    state = _state_before_a_step(env, params)
    u, scale = PREVIOUS, float(params.v_correction_scale)
    own = u + K * ERROR / scale

    def held(loss: float, late: float) -> np.ndarray:  # the base's step over a link with these faults
        return np.asarray(on_message_links(env, MessageChannel.of(loss, late)).held_correction(state, params)[0])

    np.testing.assert_allclose(held(1.0, 0.0), np.clip(own, -1, 1), rtol=1e-5, atol=1e-6)  # every one lost
    late = np.clip(own + C * (adjacency @ EARLIER - adjacency.sum(axis=1) * u), -1, 1)
    np.testing.assert_allclose(held(0.0, 1.0), late, rtol=1e-5, atol=1e-6)  # every one late
    np.testing.assert_array_equal(held(0.0, 0.0), env.held_correction(state, params)[0])  # a healthy link: to the bit
    shared = dataclasses.replace(env.config.consensus_base, late_share=0.5)  # late corrections at half the coupling
    halved = dataclasses.replace(env, config=dataclasses.replace(env.config, consensus_base=shared))
    weighed = np.asarray(on_message_links(halved, MessageChannel.of(0.0, 1.0)).held_correction(state, params)[0])
    expected = np.clip(own + 0.5 * C * (adjacency @ EARLIER - adjacency.sum(axis=1) * u), -1, 1)
    np.testing.assert_allclose(weighed, expected, rtol=1e-5, atol=1e-6)
    healthy = np.asarray(halved.held_correction(state, params)[0])  # nothing late: the share changes nothing
    np.testing.assert_array_equal(healthy, env.held_correction(state, params)[0])
    for agent in range(env.n_agents):  # an owner's federate, told which corrections came late, holds the same
        neighbours = [j for j in range(env.n_agents) if adjacency[agent, j] > 0]
        owner = OwnerPolicy(
            *("MG", agent, (0,), (), (), np.zeros(0), np.ones(0), float(params.v_correction_scale), False),
            base_error_gain=K,
            base_coupling=C,
            base_neighbours=tuple(f"MG{j}" for j in neighbours),
            base_neighbour_agents=tuple(neighbours),
            base_weights=tuple(float(adjacency[agent, j]) for j in neighbours),
            base_late_share=0.5,
        )
        reading = np.full(3, 1.0 - ERROR[agent])
        held_there = owner.held(reading, PREVIOUS[agent], [EARLIER[j] for j in neighbours], [True] * len(neighbours))
        assert held_there == pytest.approx(weighed[agent], rel=1e-5, abs=1e-6)
    assert on_message_links(env, None) is env
    with pytest.raises(ValueError, match=r"ConsensusBase.loss = 1.5 is out of range"):
        dataclasses.replace(env.config.consensus_base, loss=1.5)


# The corrections each owner heard last (receiver, sender; its own, the diagonal, is never heard).
HEARD = np.array([[0.0, 0.2, -0.1], [0.4, 0.0, 0.05], [-0.3, 0.6, 0.0]])


def test_holding_lost_corrections_a_receiver_keeps_the_last_one_it_heard_at_the_late_share(based):
    from jaxmg.rl.messages import MessageChannel
    from jaxmg.runs.trained import on_message_links

    env, params, adjacency = based
    state = _state_before_a_step(env, params)
    dtype = state.previous_action.dtype
    state = state.replace(link=state.link.replace(heard=jnp.asarray(HEARD, dtype)))
    holding = dataclasses.replace(env.config.consensus_base, hold_lost=True, late_share=0.5)
    env = dataclasses.replace(env, config=dataclasses.replace(env.config, consensus_base=holding))
    u, scale = PREVIOUS, float(params.v_correction_scale)
    own = u + K * ERROR / scale

    def held(loss: float, late: float):  # the base's step over a link with these faults, and what is heard after
        moved, heard = on_message_links(env, MessageChannel.of(loss, late)).held_correction(state, params)
        return np.asarray(moved), np.asarray(heard)

    moved, heard = held(1.0, 0.0)  # every one lost: each holds what it heard last, at half the coupling
    expected = np.clip(own + 0.5 * C * ((adjacency * HEARD).sum(axis=1) - adjacency.sum(axis=1) * u), -1, 1)
    np.testing.assert_allclose(moved, expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(heard, HEARD.astype(heard.dtype))  # and keeps it
    for agent in range(env.n_agents):  # an owner's federate that heard the same and lost them all holds the same
        neighbours = [j for j in range(env.n_agents) if adjacency[agent, j] > 0]
        fields = {"base_error_gain": K, "base_coupling": C, "base_neighbours": tuple(f"MG{j}" for j in neighbours)}
        fields |= {"base_neighbour_agents": tuple(neighbours), "base_late_share": 0.5, "base_hold_lost": True}
        fields["base_weights"] = tuple(float(adjacency[agent, j]) for j in neighbours)
        owner = OwnerPolicy(
            *("MG", agent, (0,), (), (), np.zeros(0), np.ones(0), float(params.v_correction_scale), False), **fields
        )
        controller = OwnerController(owner, 0.1)
        controller.last_heard = [float(HEARD[agent, j]) for j in neighbours]
        reading, nothing = np.full(3, 1.0 - ERROR[agent]), [None] * len(neighbours)
        there = owner.held(reading, PREVIOUS[agent], *controller.base_inputs(nothing))
        assert there == pytest.approx(moved[agent], rel=1e-5, abs=1e-6)
        dropping = dataclasses.replace(owner, base_hold_lost=False)  # the default: nothing heard, nothing coupled
        there = dropping.held(reading, PREVIOUS[agent], *OwnerController(dropping, 0.1).base_inputs(nothing))
        assert there == pytest.approx(np.clip(own[agent], -1, 1), rel=1e-5, abs=1e-6)
    moved, heard = held(0.0, 1.0)  # every one late, none lost: the interval before's, held from now on
    expected = np.clip(own + 0.5 * C * (adjacency @ EARLIER - adjacency.sum(axis=1) * u), -1, 1)
    np.testing.assert_allclose(moved, expected, rtol=1e-5, atol=1e-6)
    others = ~np.eye(env.n_agents, dtype=bool)
    np.testing.assert_allclose(heard[others], np.broadcast_to(EARLIER, HEARD.shape)[others], rtol=1e-6)
    np.testing.assert_array_equal(np.diag(heard), np.diag(HEARD))  # nobody hears itself
    faulty = on_message_links(env, MessageChannel.of(0.5, 0.0))  # half of them lost: the step carries what is heard
    action = jnp.zeros(env.n_agents, dtype)
    after = jax.jit(faulty.step_env)(state, action, params)[1]
    moved, heard = faulty.held_correction(state, params)
    np.testing.assert_array_equal(after.link.heard, heard)
    kept = np.isclose(np.asarray(heard), HEARD) & others  # each pair holds either what it heard or what arrived
    arrived = np.isclose(np.asarray(heard), np.broadcast_to(PREVIOUS, HEARD.shape)) & others
    assert np.all((kept | arrived)[others]) and kept[others].any() and arrived[others].any()
    dropping = dataclasses.replace(faulty.config.consensus_base, hold_lost=False)  # the default drops them
    plain = dataclasses.replace(faulty, config=dataclasses.replace(faulty.config, consensus_base=dropping))
    assert not np.allclose(plain.held_correction(state, params)[0], moved)
    np.testing.assert_array_equal(plain.held_correction(state, params)[1], state.link.heard)


def test_what_each_receiver_hears_of_itself_is_ignored_as_the_diagonal_of_the_graph_is():
    """Told per receiver and sender (n, n), the consensus term ignores a receiver's own entry and the graph's
    diagonal alike: it equals the term over a graph without a diagonal."""
    correction, error = np.array([0.3, -0.2, 0.05]), np.array([0.01, 0.0, -0.02])
    heard = np.array([[0.9, 0.2, -0.1], [0.4, -0.7, 0.05], [-0.3, 0.6, 0.5]])
    graph = np.ones((3, 3)) - np.eye(3)
    expected = consensus_update(correction, error, graph, 0.4, 0.3, 0.06, heard * graph)
    np.testing.assert_allclose(consensus_update(correction, error, graph, 0.4, 0.3, 0.06, heard), expected)
    np.testing.assert_allclose(consensus_update(correction, error, graph + np.eye(3), 0.4, 0.3, 0.06, heard), expected)


@pytest.mark.parametrize(
    ("coupling", "healthy_modes", "late_modes"),
    [(0.3, [0.1], [0.548, 0.6]), (0.134, [0.598], [0.268, 0.366])],  # docs/training.md: why a late link costs more
)
def test_the_consensus_term_follows_the_recursions_whose_modes_the_docs_give(coupling, healthy_modes, late_modes):
    """With no voltage error, the base's step on a healthy link is ``u <- (I - C D) u + C A u`` and on a late one
    ``u <- (I - C D) u + C A u_before``; their modes other than agreement (1) have the moduli docs/training.md
    quotes for the three owners' graph."""
    graph = np.ones((3, 3)) - np.eye(3)
    step = np.eye(3) - coupling * np.diag(graph.sum(1))
    late = np.block([[step, coupling * graph], [np.eye(3), np.zeros((3, 3))]])
    start = np.array([0.3, -0.2, 0.05])
    now, before = start, start
    healthy = start
    for t in range(1, 13):
        now, before = consensus_update(now, np.zeros(3), graph, 0.0, coupling, 1.0, before), now
        healthy = consensus_update(healthy, np.zeros(3), graph, 0.0, coupling, 1.0)
        np.testing.assert_allclose(now, (np.linalg.matrix_power(late, t) @ np.r_[start, start])[:3], atol=1e-12)
        np.testing.assert_allclose(healthy, np.linalg.matrix_power(step + coupling * graph, t) @ start, atol=1e-12)
    for matrix, modes in ((step + coupling * graph, healthy_modes), (late, late_modes)):
        moduli = np.abs(np.linalg.eigvals(matrix))
        others = np.unique(np.round(moduli[~np.isclose(np.linalg.eigvals(matrix), 1.0)], 3))
        np.testing.assert_allclose(others, modes, atol=1e-3)


def test_an_environment_with_absolute_actions_refuses_a_base_it_would_ignore(based):
    env, params, _ = based
    absolute = dataclasses.replace(env, config=dataclasses.replace(env.config, action_mode="absolute"))
    _, state = absolute.reset_to(
        scenarios(gfm_index=[0], dv=[0.0], dp=[0.0], start_s=[9.0], duration_s=[1.0]).take(0), params
    )
    with pytest.raises(ValueError, match="needs the incremental action mode, got 'absolute'"):
        absolute.step_env(state, jnp.zeros(env.n_agents), params)


def _config(**changes) -> TrainConfig:
    return TrainConfig(**{**PRESETS["robust"], "n_envs": 2, "total_env_steps": 20, "buffer_size": 32, **changes})


def test_the_trainer_gives_every_owner_the_base_on_the_case_graph_and_no_learner_more(islanded_case, env_and_params):
    trainer, _ = make_trainer(islanded_case, _config(consensus_base_gain=K, consensus_base_coupling=C), env_and_params)
    base = trainer.deployed_env.config.consensus_base  # deployed as trained
    assert base == ConsensusBase(K, C, ((0.0, 1.0, 1.0), (1.0, 0.0, 1.0), (1.0, 1.0, 0.0)))
    assert trainer.communication_graph is None  # the base's link carries corrections, no message or reward
    plain, _ = make_trainer(islanded_case, _config(), env_and_params)
    assert plain.env.config.consensus_base is None
    over_faults = _config(consensus_base_gain=K, consensus_base_coupling=C, consensus_base_faulty_links=True)
    faulty, _ = make_trainer(islanded_case, over_faults, env_and_params)
    assert faulty.env.config.consensus_base == dataclasses.replace(base, loss=0.25, late=0.25, delay=1)  # messages'
    assert faulty.deployed_env.config.consensus_base == base  # judged on healthy links unless a command says not
    weighing = _config(consensus_base_gain=K, consensus_base_coupling=C, consensus_base_late_share=0.45)
    trainer, _ = make_trainer(islanded_case, weighing, env_and_params)
    assert trainer.deployed_env.config.consensus_base == dataclasses.replace(base, late_share=0.45)
    holding = _config(consensus_base_gain=K, consensus_base_coupling=C, consensus_base_hold_lost=True)
    trainer, _ = make_trainer(islanded_case, holding, env_and_params)
    assert trainer.deployed_env.config.consensus_base == dataclasses.replace(base, hold_lost=True)
    banded = _config(consensus_base_gain=K, consensus_base_coupling=C, consensus_base_dead_band=0.006)
    trainer, _ = make_trainer(islanded_case, banded, env_and_params)
    assert trainer.deployed_env.config.consensus_base == dataclasses.replace(base, dead_band=0.006)
    reading_back = _config(consensus_base_gain=K, consensus_base_coupling=C, consensus_base_readback_gain=0.3)
    trainer, _ = make_trainer(islanded_case, reading_back, env_and_params)
    assert trainer.deployed_env.config.consensus_base == dataclasses.replace(base, readback_gain=0.3)
    check_carried(trainer)  # the owners' federates read their GFMs back (tests/test_gridlabd.py)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"action_mode": "absolute"}, "--consensus-base-gain and --consensus-base-coupling need --action-mode"),
        ({"learners": "central"}, "--consensus-base-gain needs per-agent learners"),
        (
            {"consensus_base_coupling": 0.0, "consensus_base_late_share": 0.5},
            "--consensus-base-late-share needs a consensus base (--consensus-base-gain or",
        ),
        (
            {"consensus_base_coupling": 0.0, "consensus_base_hold_lost": True},
            "--consensus-base-hold-lost needs a consensus base (--consensus-base-gain or",
        ),
        (
            {"consensus_base_coupling": 0.0, "consensus_base_dead_band": 0.006},
            "--consensus-base-dead-band needs a consensus base (--consensus-base-gain or",
        ),
        (
            {"consensus_base_coupling": 0.0, "consensus_base_readback_gain": 0.3},
            "--consensus-base-readback-gain needs a consensus base (--consensus-base-gain or",
        ),
        (
            {"consensus_base_coupling": 0.0, "consensus_base_faulty_links": True},
            "--consensus-base-faulty-links needs a consensus base (--consensus-base-gain or",
        ),
    ],
)
def test_what_cannot_hold_a_base_controller_refuses_it_in_one_line(changes, message):
    with pytest.raises(ConfigError) as error:
        _config(**{"consensus_base_coupling": C, **changes})
    assert message in error.value.message(lambda field: "--" + field.replace("_", "-"))
