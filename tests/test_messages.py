"""Learned messages between owners (jaxmg.rl.messages): what a message carries, who hears it and when, how a lost
or late one reads, that an owner's action depends on a neighbour only through that neighbour's message about an
older reading, and that the receivers' losses train the senders' encoders (and nobody else's)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.grid.case import load_case
from jaxmg.rl.messages import MessageChannel, draw_delivery, graph_array, heard, message_readings
from jaxmg.rl.normalization import normalize
from jaxmg.rl.options import ConfigError
from jaxmg.rl.replay import Transition
from jaxmg.rl.trainer import PRESETS, TrainConfig, make_trainer
from jaxmg.runs.trained import policy_fn


@pytest.fixture(scope="module")
def talking():
    """A small trainer of the robust preset whose owners send 4-entry messages, its params and initial state."""
    small = {**PRESETS["robust"], "n_envs": 4, "total_env_steps": 40, "buffer_size": 64, "message_size": 4}
    trainer, params = make_trainer(load_case("ieee123_3mg"), TrainConfig(**small))
    return trainer, params, trainer.init(jax.random.key(0), params)


def test_an_owner_hears_the_mean_of_its_neighbours_messages_that_arrived_and_their_share():
    graph = graph_array(((0, 1, 1), (1, 0, 0), (1, 1, 1)))  # 1 listens to 0 alone; nobody to itself
    messages = jnp.asarray([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]])
    everyone = jnp.ones((3, 3), bool)
    np.testing.assert_allclose(heard(messages, graph, everyone), [[-0.5, 0.0, 1.0], [1.0, 0.0, 1.0], [0.5, 0.5, 1.0]])
    lost_from_2 = everyone.at[:, 2].set(False)
    np.testing.assert_allclose(heard(messages, graph, lost_from_2), [[0.0, 1.0, 0.5], [1.0, 0.0, 1.0], [0.5, 0.5, 1.0]])
    # Nothing arrived: silence (a zero message) and a share of 0, not a stale or invented value.
    np.testing.assert_allclose(heard(messages, graph, ~everyone), np.zeros((3, 3)))


def test_a_message_encodes_the_reading_one_interval_old_or_two_when_late():
    width, history = 3, 3
    obs = jnp.arange(2 * (history * width + 1), dtype=jnp.float32).reshape(2, -1)  # two senders; + a correction
    age = jnp.asarray([1, 2])
    np.testing.assert_array_equal(message_readings(obs, width, age), [obs[0, 3:6], obs[1, 6:9]])
    ages, arrived = draw_delivery(jax.random.key(0), MessageChannel.of(0.3, 0.5), (20000, 3))
    assert set(np.unique(ages)) == {1, 2} and abs(float(jnp.mean(ages == 2)) - 0.5) < 0.02
    assert abs(float(jnp.mean(~arrived)) - 0.3) < 0.01
    healthy_ages, healthy_arrived = draw_delivery(jax.random.key(1), MessageChannel.healthy(), (100, 3))
    assert bool(jnp.all(healthy_ages == 1)) and bool(jnp.all(healthy_arrived))


def test_an_owner_acts_on_a_neighbours_older_reading_through_its_message_and_never_on_its_newest(talking):
    trainer, _, state = talking
    graph = ((0, 1, 0), (0, 0, 0), (0, 0, 0))  # owner 0 listens to owner 1; nobody else listens
    trainer = dataclasses.replace(trainer, communication_graph=graph)
    obs = state.obs[:1]
    width = trainer.env.observed_phases_per_agent

    def actions(moved):
        return np.asarray(trainer.policy_action(state.agents, state.stats, moved, jax.random.key(0), True))[0]

    base = actions(obs)
    newest_of_1 = obs.at[0, 1, :width].add(0.004)
    older_of_1 = obs.at[0, 1, width : 2 * width].add(0.004)
    older_of_2 = obs.at[0, 2, width : 2 * width].add(0.004)
    assert actions(newest_of_1)[0] == base[0]  # the newest reading is the neighbour's own, not yet sent
    assert actions(older_of_1)[0] != base[0]  # the one before it reached owner 0 as a message
    assert actions(older_of_2)[0] == base[0]  # owner 0 does not listen to owner 2
    assert actions(older_of_1)[2] == base[2]  # owner 2 listens to nobody, and its own older reading is unchanged


def test_the_receivers_losses_train_the_senders_encoders_and_only_those_that_are_heard(talking):
    trainer, _, state = talking
    trainer = dataclasses.replace(trainer, communication_graph=((0, 1, 0), (1, 0, 0), (0, 0, 0)))  # nobody hears 2
    obs = normalize(state.stats, state.obs)  # (4 envs, 3 owners, obs): the batch, with readings moved at random
    obs = obs + 0.5 * jax.random.normal(jax.random.key(3), obs.shape) * (obs != 0)
    n = obs.shape[0]
    batch = Transition(
        obs=obs, action=jnp.zeros((n, 3, 1)), reward=-jnp.ones((n, 3)), next_obs=obs[::-1], done=jnp.zeros((n, 3))
    )
    keys = jax.random.split(jax.random.key(4), trainer.n_learners)
    agents, _ = jax.jit(trainer.update_with_messages)(state.agents, batch, keys, jnp.bool_(True), jax.random.key(5))
    pairs = zip(jax.tree_util.tree_leaves(agents.encoder), jax.tree_util.tree_leaves(state.agents.encoder), strict=True)
    steps = [np.abs(np.asarray(new) - np.asarray(old)).reshape(3, -1).max(axis=1) for new, old in pairs]
    moved = np.max(steps, axis=0)
    assert moved[0] > 0 and moved[1] > 0 and moved[2] == 0.0, moved


def test_messages_refuse_a_central_learner_and_a_history_too_short_for_their_age():
    with pytest.raises(ConfigError, match="per-agent"):
        TrainConfig(learners="central", aggregator="none", message_size=4)
    with pytest.raises(ConfigError, match="at least 3"):
        TrainConfig(message_size=4, observation_history=2)
    TrainConfig(message_size=4, observation_history=2, message_late=0.0)  # one interval old fits


def test_over_a_dead_channel_the_deployed_policy_acts_on_silence(talking):
    trainer, _, state = talking
    policy, carry = policy_fn(trainer, state, MessageChannel.of(1.0, 0.0))
    obs = state.obs[0]
    action, carry = policy(obs, carry)
    silent = jnp.concatenate([normalize(state.stats, obs), jnp.zeros((3, trainer.heard_size))], axis=-1)
    alone = jax.vmap(lambda agent, o: trainer.sac.act(agent, o, jax.random.key(0), True))(state.agents, silent)
    np.testing.assert_allclose(np.asarray(action), np.asarray(alone[:, 0]), rtol=1e-6)
    healthy, _ = policy_fn(trainer, state)[0](obs, jax.random.key(0))
    assert not np.allclose(np.asarray(healthy), np.asarray(action))  # what the neighbours say matters
