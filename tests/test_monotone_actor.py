"""The monotone actor (``--monotone-actor``): its correction never rises with a voltage reading, it holds its
correction at readings on their set values, and so false data of +-b cannot move where it settles by more
than b when its buses move together."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.rl.networks import Actor
from jaxmg.rl.trainer import TrainConfig, Trainer

READINGS, FREE = 9, 3


def _trained_like_actor(seed: int):
    """A monotone actor with its free parameters moved far from their start, as training moves them."""
    actor = Actor((16, 16), 1, monotone_mask=(1.0,) * READINGS + (0.0,) * FREE)
    params = actor.init(jax.random.key(seed), jnp.zeros((1, READINGS + FREE)))
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.key(seed + 1), len(leaves))
    moved = [leaf + 2.0 * jax.random.normal(k, leaf.shape) for leaf, k in zip(leaves, keys, strict=True)]
    params = jax.tree_util.tree_unflatten(tree, moved)
    return jax.jit(lambda obs: actor.apply(params, obs)[0][..., 0])


@pytest.mark.parametrize("seed", [0, 1])
def test_the_mean_never_rises_with_a_reading_and_is_zero_at_the_set_values(seed):
    mean = _trained_like_actor(seed)
    points = jax.random.normal(jax.random.key(seed + 7), (64, READINGS + FREE)) * 3.0
    slopes = jax.jit(jax.vmap(jax.grad(lambda x: mean(x[None])[0])))(points)
    assert float(jnp.max(slopes[:, :READINGS])) <= 0.0
    assert float(jnp.max(jnp.abs(slopes[:, READINGS:]))) > 0.0  # the free inputs are not constrained
    assert abs(float(mean(jnp.zeros((1, READINGS + FREE)))[0])) < 1e-5  # zero, to float32 rounding under jit


@pytest.mark.parametrize("seed", [0, 1])
def test_false_data_of_b_moves_where_it_settles_by_at_most_b(seed):
    """Readings ``x + b`` (every bus at ``x`` from its set value, false data ``b`` within +-beta): the increment is
    >= 0 at ``x = -beta`` and <= 0 at ``x = beta``, so the readings' settling point lies in [-beta, beta]."""
    mean = _trained_like_actor(seed)
    beta = 0.4
    false = jax.random.uniform(jax.random.key(seed + 3), (256, READINGS), minval=-beta, maxval=beta)
    free = jnp.zeros((256, FREE))
    below = mean(jnp.concatenate([false - beta, free], axis=1))
    above = mean(jnp.concatenate([false + beta, free], axis=1))
    assert float(jnp.min(below)) >= 0.0 and float(jnp.max(above)) <= 0.0


def test_the_trainer_constrains_exactly_the_voltage_readings(env_and_params):
    env, _ = env_and_params
    off = Trainer(env, TrainConfig(n_envs=4))
    assert off.monotone_mask is None and off.sac.monotone_mask is None
    for learners, copies in (("per_agent", 1), ("central", env.n_agents)):
        trainer = Trainer(env, TrainConfig(n_envs=4, monotone_actor=True, learners=learners))
        mask = np.asarray(trainer.monotone_mask)
        assert mask.size == trainer.sac.obs_size and mask.sum() == copies * env.observed_voltage_width
        per_agent = mask.reshape(copies, -1)
        assert np.all(per_agent[:, : env.observed_voltage_width] == 1.0)


def test_the_owners_policy_files_refuse_a_monotone_actor_in_one_line(env_and_params, tmp_path):
    from validate.cosim.owner_policy import PolicyFileError, export_owner_policies

    env, _ = env_and_params
    trainer = Trainer(env, TrainConfig(n_envs=4, monotone_actor=True))
    with pytest.raises(PolicyFileError, match="monotone actor"):
        export_owner_policies(env, trainer, None, tmp_path / "owners")  # type: ignore[arg-type]
    assert not (tmp_path / "owners").exists()
