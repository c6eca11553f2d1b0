"""The neighbourhood reward (``TrainConfig.neighbour_reward``): what each owner's learner is trained on, who it
hears, and what is refused."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.rl.trainer import PRESETS, TrainConfig, make_trainer


@pytest.fixture(scope="module")
def built(islanded_case, env_and_params):
    """The default case and its environment (the session's), so that no trainer below builds the model again."""
    return islanded_case, env_and_params


def _config(**changes) -> TrainConfig:
    return TrainConfig(**{**PRESETS["robust"], "n_envs": 2, "total_env_steps": 20, "buffer_size": 32, **changes})


def test_an_owner_is_trained_on_a_share_of_its_reward_and_of_the_mean_its_neighbours_send(built):
    case, base = built
    trainer, _ = make_trainer(case, _config(neighbour_reward=0.5), base)
    assert trainer.communication_graph == ((0.0, 1.0, 1.0), (1.0, 0.0, 1.0), (1.0, 1.0, 0.0))  # the case's ties
    # Owner 0 hears owner 1; owner 1 nobody, so it keeps its own; owner 2 hears 0 and 1 (receiver i, sender j).
    # An owner's own entry in the graph is ignored.
    trainer = dataclasses.replace(trainer, communication_graph=((1, 1, 0), (0, 0, 0), (1, 1, 0)))
    reward = jnp.asarray([[-1.0, -2.0, -4.0], [0.0, -8.0, 0.0]])  # (envs, owners)
    np.testing.assert_allclose(trainer.learner_reward(reward), [[-1.5, -2.0, -2.75], [-4.0, -8.0, -2.0]])
    # A share of 1: the neighbours' mean alone; on the case's complete graph 2/3 is the mean of all three.
    everyone = dataclasses.replace(trainer, communication_graph=((0, 1, 1), (1, 0, 1), (1, 1, 0)))
    team = dataclasses.replace(everyone, config=dataclasses.replace(trainer.config, neighbour_reward=2 / 3))
    np.testing.assert_allclose(team.learner_reward(reward), [[-7 / 3] * 3, [-8 / 3] * 3], rtol=1e-6)


def test_without_a_weight_each_owner_keeps_its_own_reward_and_a_central_learner_the_sum(built):
    case, base = built
    reward = jnp.asarray([[-1.0, -2.0, -4.0]])
    own, _ = make_trainer(case, _config(), base)
    assert own.communication_graph is None  # nothing is sent
    np.testing.assert_array_equal(own.learner_reward(reward), reward)
    central, _ = make_trainer(case, _config(learners="central"), base)
    np.testing.assert_array_equal(central.learner_reward(reward), [[-7.0]])
    with pytest.raises(ValueError, match="per-owner learners"):
        make_trainer(case, _config(learners="central", neighbour_reward=1.0), base)
