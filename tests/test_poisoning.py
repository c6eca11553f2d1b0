"""A compromised owner's poisonings, clipping before the secure sum, and differential privacy."""

from __future__ import annotations

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.errors import UsageError
from jaxmg.rl import poisoning, privacy
from jaxmg.rl.aggregation import chain
from jaxmg.rl.aggregators import clipped_secure_mean, mean_over_agents
from jaxmg.rl.sac import SACConfig
from jaxmg.rl.secure_aggregation import FRACTION_BITS
from jaxmg.rl.trainer import TrainConfig, Trainer, TrainState
from train import fedsac

OWNERS, SIZE = 5, 40


def _critics(seed: int = 0):
    """A last aggregate and five owners' critics, each the aggregate plus a small honest update."""
    keys = jax.random.split(jax.random.key(seed), 3)
    reference = {"w": jax.random.normal(keys[0], (SIZE,)), "b": jax.random.normal(keys[1], (2,))}
    updates = 0.01 * jax.random.normal(keys[2], (OWNERS, SIZE + 2))
    stacked = {"w": reference["w"] + updates[:, :SIZE], "b": reference["b"] + updates[:, SIZE:]}
    return stacked, reference


def _rows(stacked) -> np.ndarray:
    return np.concatenate([np.asarray(stacked["b"]), np.asarray(stacked["w"])], axis=1)  # ravel_pytree's order


def _vector(tree) -> np.ndarray:
    return np.concatenate([np.asarray(tree["b"]), np.asarray(tree["w"])])


def _send(transform, stacked, reference, seed: int = 0):
    """``stacked`` (one critic) through ``transform`` with ``reference`` as the last aggregate, for those that
    keep one."""
    aggregate = jax.tree_util.tree_map(lambda r, x: jnp.broadcast_to(r, x.shape), reference, stacked)
    state = transform.record(transform.init((stacked,)), (aggregate,))  # after a round that aggregated to it
    return transform.update((stacked,), state, jax.random.key(seed))[0][0]


def _poison(name, stacked, reference, owner, seed: int = 0, stale=None):
    return _send(poisoning.poison(name, owner, lambda: (stale,)), stacked, reference, seed)


@pytest.mark.parametrize("name", [p for p in poisoning.POISONINGS if p != "none"])
def test_a_poisoning_changes_the_compromised_owners_row_only(name):
    stacked, reference = _critics()
    stale = jax.tree_util.tree_map(jnp.zeros_like, reference)
    sent = _poison(name, stacked, reference, 2, seed=1, stale=stale)
    before, after = _rows(stacked), _rows(sent)
    np.testing.assert_array_equal(np.delete(after, 2, axis=0), np.delete(before, 2, axis=0))
    assert not np.allclose(after[2], before[2])


def test_an_unknown_poisoning_is_refused_by_name():
    with pytest.raises(ValueError, match=r"poisoning must be one of .* got 'none'"):
        poisoning.poison("none", 0)


def test_sign_flip_reverses_and_scales_the_update():
    stacked, reference = _critics()
    sent = _poison("sign_flip", stacked, reference, 0)
    centre = _vector(reference)
    np.testing.assert_allclose(
        _rows(sent)[0] - centre, -poisoning.SIGN_FLIP_SCALE * (_rows(stacked)[0] - centre), rtol=1e-4, atol=1e-6
    )


def test_gaussian_noise_has_the_rows_scale():
    stacked, reference = _critics()
    sent = _poison("gaussian", stacked, reference, 1, seed=3)
    noise = _rows(sent)[1] - _rows(stacked)[1]
    rms = np.sqrt(np.mean(_rows(stacked)[1] ** 2))
    assert 0.6 * rms < noise.std() < 1.4 * rms


def test_normalized_has_an_honest_length_and_turns_against_the_honest_direction():
    stacked, reference = _critics()
    owner = 3
    sent = _poison("normalized", stacked, reference, owner)
    updates = _rows(stacked) - _vector(reference)
    honest = np.delete(updates, owner, axis=0)
    poisoned = _rows(sent)[owner] - _vector(reference)
    np.testing.assert_allclose(np.linalg.norm(poisoned), np.median(np.linalg.norm(honest, axis=1)), rtol=1e-4)
    direction = honest.mean(axis=0)
    cosine = poisoned @ direction / (np.linalg.norm(poisoned) * np.linalg.norm(direction))
    assert cosine == pytest.approx(-1.0, abs=1e-5)
    # Inside the honest spread: no farther from the aggregate than the farthest honest update.
    assert np.linalg.norm(poisoned) <= np.linalg.norm(honest, axis=1).max()


def test_the_stale_message_is_a_fixed_first_critic():
    def init(key):
        critic = {"w": jax.random.normal(key, (3,))}
        return SimpleNamespace(critic=critic, target_critic={"w": jax.random.normal(jax.random.fold_in(key, 1), (3,))})

    first, again = poisoning.stale_critics(init), poisoning.stale_critics(init)
    np.testing.assert_array_equal(first[0]["w"], again[0]["w"])


def test_clipping_before_the_secure_sum_bounds_a_poisoned_owner():
    stacked, reference = _critics()
    poisoned = _poison("sign_flip", stacked, reference, 0)
    centre = _vector(reference)
    lengths = np.linalg.norm(_rows(stacked) - centre, axis=1)
    radius = np.median(np.linalg.norm(_rows(poisoned) - centre, axis=1))
    honest_mean = np.delete(_rows(stacked), 0, axis=0).mean(axis=0)
    clipped = _rows(clipped_secure_mean(poisoned, reference, jax.random.key(5)))[0]
    plain = _rows(mean_over_agents(poisoned))[0]
    # The honest owners' updates are short: clipped to the median length, the poisoned one moves the mean by at
    # most (its clipped length + an honest one) / owners, plus the quantisation.
    bound = (radius + lengths.max()) / OWNERS + 2.0 ** -(FRACTION_BITS - 1)
    assert np.linalg.norm(clipped - honest_mean) <= bound
    assert np.linalg.norm(plain - honest_mean) > 2 * bound


def test_clipping_changes_nothing_when_every_update_is_as_long():
    stacked, reference = _critics()
    centre = _vector(reference)
    updates = _rows(stacked) - centre
    unit = updates / np.linalg.norm(updates, axis=1, keepdims=True) * 0.05
    equal = {"b": jnp.asarray(centre[:2] + unit[:, :2]), "w": jnp.asarray(centre[2:] + unit[:, 2:])}
    clipped = _rows(clipped_secure_mean(equal, reference, jax.random.key(0)))[0]
    np.testing.assert_allclose(clipped, _rows(equal).mean(axis=0), atol=2.0**-FRACTION_BITS)


def test_differential_privacy_clips_every_update_and_adds_the_noise_of_its_multiplier():
    stacked, reference = _critics()
    centre = _vector(reference)
    clipped = _rows(_send(privacy.clip(0.001), stacked, reference)) - centre
    np.testing.assert_allclose(np.linalg.norm(clipped, axis=1), 0.001, rtol=1e-3)
    noisy = _send(chain(privacy.clip(0.001), privacy.noise(0.001, 2.0)), stacked, reference)
    noise_of_sum = (_rows(noisy) - centre - clipped).sum(axis=0)
    assert noise_of_sum.std() == pytest.approx(2.0 * 0.001, rel=0.3)


def test_epsilon_comes_from_the_accountant_and_falls_with_the_noise():
    assert privacy.epsilon(0.0, 100, 1e-5) == float("inf")
    assert privacy.epsilon(1.0, 0, 1e-5) == 0.0
    small, large = privacy.epsilon(1.0, 100, 1e-5), privacy.epsilon(4.0, 100, 1e-5)
    assert np.isfinite(small) and large < small
    assert privacy.epsilon(4.0, 200, 1e-5) > large  # more rounds spend more


@pytest.mark.parametrize("start, every, total", [(100, 10, 2344), (0, 10, 95), (4, 2, 80), (5, 3, 4)])
def test_aggregation_rounds_follow_the_schedule(start, every, total):
    from jaxmg.rl.aggregators import is_aggregation_step

    counted = int(np.sum(np.asarray(is_aggregation_step(jnp.arange(1, total + 1), start, every))))
    assert privacy.aggregation_rounds(total, start, every) == counted


def test_trainer_keeps_the_last_aggregate_only_for_the_configs_that_read_it(env_and_params):
    env, params = env_and_params
    tiny = {"n_envs": 4, "total_env_steps": 8, "random_env_steps": 8, "sac": SACConfig(batch_size=8)}
    plain = Trainer(env, TrainConfig(**tiny)).init(jax.random.key(0), params)
    assert type(plain) is TrainState and not jax.tree_util.tree_leaves(plain.aggregation)
    for fields in ({"poisoning": "normalized"}, {"aggregator": "clipped_secagg"}, {"dp_clip_norm": 1.0}):
        state = Trainer(env, TrainConfig(**tiny, **fields)).init(jax.random.key(0), params)
        keeping = [own for own in state.aggregation if jax.tree_util.tree_leaves(own)]
        assert len(keeping) == 1, fields
        for kept, critic in zip(
            jax.tree_util.tree_leaves(keeping[0][0]), jax.tree_util.tree_leaves(state.agents.critic), strict=True
        ):  # the last aggregate before any round: the owners' mean critic
            np.testing.assert_allclose(np.asarray(kept), np.asarray(critic).mean(axis=0), rtol=1e-6)


def test_a_poisoning_or_privacy_config_that_cannot_work_is_refused(env_and_params):
    with pytest.raises(ValueError, match="poisoning must be one of"):
        TrainConfig(poisoning="lies")
    with pytest.raises(ValueError, match="per-agent learners"):
        TrainConfig(poisoning="stale", aggregator="none")
    with pytest.raises(ValueError, match="needs a dp_clip_norm"):
        TrainConfig(dp_noise_multiplier=1.0)
    with pytest.raises(ValueError, match="aggregator 'median'"):
        TrainConfig(dp_clip_norm=1.0, aggregator="median")
    env, _ = env_and_params
    with pytest.raises(ValueError, match="poisoned_owner 3: there are 3 owners"):
        Trainer(env, TrainConfig(poisoning="stale", poisoned_owner=3))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--mode", "decentralized", "--poisoning", "stale"], "a poisoning needs per-agent learners"),
        (["--dp-noise-multiplier", "1"], "--dp-noise-multiplier needs a --dp-clip-norm"),
        (["--aggregator", "median", "--dp-clip-norm", "1"], "got aggregator 'median'"),
    ],
)
def test_train_fedsac_refuses_a_bad_poisoning_or_privacy_flag_in_one_line(argv, message, tmp_path):
    with pytest.raises(UsageError) as refused:
        fedsac.parse_args([*argv, "--out", str(tmp_path / "run")])
    assert message in str(refused.value) and "\n" not in str(refused.value)
    assert not (tmp_path / "run").exists()
