"""The vertical critic (jaxmg.rl.vertical): the owners' embeddings combined by the registry's rules (secure
aggregation to within its quantisation, with the mean's gradient), information about the other owners reaching the
critics only through the combination and never the actors, and every owner's encoder trained by the critics."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.grid.case import load_case
from jaxmg.rl.normalization import normalize
from jaxmg.rl.options import ConfigError
from jaxmg.rl.replay import Transition
from jaxmg.rl.secure_aggregation import FRACTION_BITS
from jaxmg.rl.trainer import PRESETS, TrainConfig, make_trainer
from jaxmg.rl.vertical import combine

SMALL = {**PRESETS["robust"], "n_envs": 4, "total_env_steps": 40, "buffer_size": 64}


@pytest.fixture(scope="module")
def vertical():
    """A small trainer whose owners' critics read the mean of 4-entry embeddings, its params and initial state."""
    trainer, params = make_trainer(load_case("ieee123_3mg"), TrainConfig(**SMALL, vertical_embedding=4))
    return trainer, params, trainer.init(jax.random.key(0), params)


def test_the_embeddings_are_combined_sample_by_sample_by_the_registrys_rules():
    embeddings = jax.random.uniform(jax.random.key(0), (5, 2, 3, 4), minval=-1.0, maxval=1.0)  # (..., owners, k)
    key = jax.random.key(1)
    np.testing.assert_allclose(combine("mean", embeddings, key), embeddings.mean(axis=-2), rtol=1e-6)
    np.testing.assert_allclose(combine("median", embeddings, key), np.median(embeddings, axis=-2), rtol=1e-6)
    secure = combine("secagg", embeddings, key)
    np.testing.assert_allclose(secure, embeddings.mean(axis=-2), atol=2.0**-FRACTION_BITS)
    weights = jax.random.normal(jax.random.key(2), (5, 2, 4))
    grad_secure = jax.grad(lambda z: jnp.sum(weights * combine("secagg", z, key)))(embeddings)
    grad_mean = jax.grad(lambda z: jnp.sum(weights * z.mean(axis=-2)))(embeddings)
    np.testing.assert_allclose(grad_secure, grad_mean, rtol=1e-6)
    with pytest.raises(ValueError, match="vertical rule"):
        combine("clipped_secagg", embeddings, key)


def test_another_owners_readings_reach_the_critics_through_the_combination_and_never_the_actors(vertical):
    trainer, _, state = vertical
    obs = normalize(state.stats, state.obs[:1])
    moved = obs.at[0, 1, :3].add(0.7)  # owner 1's newest readings
    action = jnp.zeros((1, 3, 1))

    def actions(o):
        return np.asarray(trainer.policy_action(state.agents, state.stats, o, jax.random.key(0), True))[0]

    raw, raw_moved = state.obs[:1], state.obs[:1].at[0, 1, :3].add(0.002)
    assert actions(raw)[0] == actions(raw_moved)[0] and actions(raw)[1] != actions(raw_moved)[1]

    def q_of_owner_0(o):
        seen = trainer.with_combination(state.agents.encoder, o, action, jax.random.key(0))
        critic = jax.tree_util.tree_map(lambda leaf: leaf[0], state.agents.critic)
        return np.asarray(trainer.sac.critic_output(critic, seen[:, 0], action[:, 0]))

    assert not np.allclose(q_of_owner_0(obs), q_of_owner_0(moved))


@pytest.mark.slow
def test_one_update_trains_every_owners_encoder_through_the_critics(vertical):
    trainer, _, state = vertical
    obs = normalize(state.stats, state.obs)
    obs = obs + 0.5 * jax.random.normal(jax.random.key(3), obs.shape) * (obs != 0)
    batch = Transition(
        obs=obs,
        action=jax.random.uniform(jax.random.key(4), (4, 3, 1), minval=-1, maxval=1),
        reward=-jnp.ones((4, 3)),
        next_obs=obs,
        done=jnp.zeros((4, 3)),
    )
    keys = jax.random.split(jax.random.key(5), 3)
    agents, metrics = trainer.update_with_vertical_critic(
        state.agents, batch, keys, jnp.asarray(True), jax.random.key(6)
    )
    moved = jax.tree_util.tree_map(lambda new, old: np.abs(np.asarray(new - old)).max(axis=tuple(range(1, new.ndim))),
                                   agents.encoder, state.agents.encoder)  # fmt: skip
    assert np.all(np.max(np.stack(jax.tree_util.tree_leaves(moved)), axis=0) > 0)  # every owner's encoder moved
    assert all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree_util.tree_leaves((agents, metrics)))


def test_the_vertical_critic_is_refused_for_a_central_learner_and_beside_messages():
    with pytest.raises(ConfigError):
        TrainConfig(**SMALL, vertical_embedding=4, learners="central", aggregator="none")
    with pytest.raises(ConfigError):
        TrainConfig(**SMALL, vertical_embedding=4, message_size=4)
