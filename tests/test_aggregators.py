"""The robust aggregation rules: each is the mean when the owners agree, and each keeps the honest owners'
critic when one owner sends a poisoned one, where the mean does not."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from jaxmg.rl.aggregation import aggregation_round
from jaxmg.rl.aggregators import AGGREGATORS, check_learners, krum, mean_over_agents, trimmed_mean
from jaxmg.rl.sac import SAC, SACConfig
from jaxmg.rl.secure_aggregation import FRACTION_BITS, masked_critics, pair_masks, secure_mean, unmasked_mean

ROBUST = ("median", "trimmed", "krum", "geometric_median", "centered_clip")


def _critics(n: int, poisoned: bool, key: int = 0):
    """``n`` owners' critics as a small two-leaf pytree: the honest ones near a common critic, the last one
    (if ``poisoned``) that critic sign-flipped and scaled by 10."""
    k1, k2, k3 = jax.random.split(jax.random.key(key), 3)
    common = {"kernel": jax.random.normal(k1, (6, 4)), "bias": jax.random.normal(k2, (4,))}
    noise = jax.tree_util.tree_map(lambda c: 0.01 * jax.random.normal(k3, (n, *c.shape)), common)
    stacked = jax.tree_util.tree_map(lambda c, e: c[None] + e, common, noise)
    if poisoned:
        stacked = jax.tree_util.tree_map(lambda x: x.at[-1].set(-10.0 * x[-1]), stacked)
    honest = jax.tree_util.tree_map(lambda x: jnp.mean(x[: n - 1] if poisoned else x, axis=0), stacked)
    return stacked, honest


def _aggregate(name: str, stacked, reference=None):
    """The rule ``name`` applied (jitted) to one stacked critic; ``reference``: the last aggregate, for a rule that
    keeps one (its initial state otherwise)."""
    rule = AGGREGATORS[name]
    state = rule.init((stacked,))
    if reference is not None:  # the state after a round whose aggregate was ``reference``
        state = rule.record(
            state, (jax.tree_util.tree_map(lambda r, x: jnp.broadcast_to(r, x.shape), reference, stacked),)
        )
    out, _ = jax.jit(lambda c, s, k: aggregation_round(rule, c, s, k))((stacked,), state, jax.random.key(0))
    return out[0]


def _norm(tree) -> float:
    return float(jnp.sqrt(sum(jnp.sum(leaf**2) for leaf in jax.tree_util.tree_leaves(tree))))


def _distance(out, target) -> float:
    """The largest Euclidean distance from an owner's aggregated critic (``out``, stacked) to ``target``."""
    rows = out["kernel"].shape[0]
    return max(_norm(jax.tree_util.tree_map(lambda o, t, k=k: o[k] - t, out, target)) for k in range(rows))


@pytest.mark.parametrize("name", sorted(set(AGGREGATORS) - {"none"}))
def test_every_rule_gives_every_owner_one_critic_and_is_the_mean_when_the_owners_agree(name):
    stacked, _ = _critics(5, poisoned=False)
    same = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x[:1], x.shape), stacked)
    reference = jax.tree_util.tree_map(lambda x: 0.9 * jnp.mean(x, axis=0), stacked)  # a last aggregate
    out = _aggregate(name, same, reference)
    for new, old in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(same), strict=True):
        np.testing.assert_allclose(np.asarray(new), np.asarray(old), rtol=1e-5, atol=2.0**-FRACTION_BITS)
    out = _aggregate(name, stacked, reference)
    for leaf in jax.tree_util.tree_leaves(out):
        np.testing.assert_array_equal(np.asarray(leaf), np.broadcast_to(np.asarray(leaf[0]), leaf.shape))


@pytest.mark.parametrize("name", ROBUST)
def test_one_poisoned_owner_of_five_moves_a_robust_rule_little_and_the_mean_far(name):
    stacked, honest = _critics(5, poisoned=True)
    scale = _norm(honest)
    assert _distance(mean_over_agents(stacked), honest) > scale  # the mean is dragged past the critic itself
    assert _distance(_aggregate(name, stacked), honest) < 0.05 * scale


@pytest.mark.parametrize("name", ("median", "trimmed", "geometric_median", "centered_clip"))
def test_with_three_owners_one_liar_is_outvoted(name):
    stacked, honest = _critics(3, poisoned=True)
    scale = _norm(honest)
    assert _distance(_aggregate(name, stacked), honest) < 0.05 * scale


def test_rules_that_need_more_owners_say_how_many():
    stacked, _ = _critics(3, poisoned=True)
    with pytest.raises(ValueError, match=r"^Krum needs at least 5 learners against 1 poisoned, got 3$"):
        krum(stacked)
    with pytest.raises(ValueError, match=r"^aggregator 'krum': Krum needs at least 5 learners"):
        check_learners("krum", 3)
    check_learners("krum", 5)
    check_learners("median", 3)
    with pytest.raises(ValueError, match=r"needs more than 4 learners"):
        trimmed_mean(stacked, trimmed=2)


def test_secure_aggregation_receives_only_masked_critics_and_still_gets_their_mean():
    sac = SAC(SACConfig(), obs_size=28, action_size=1)
    critics = jax.vmap(sac.init)(jax.random.split(jax.random.key(0), 3)).critic
    rows = np.stack(
        [np.asarray(ravel_pytree(jax.tree_util.tree_map(lambda x, k=k: x[k], critics))[0]) for k in range(3)]
    )
    masked = np.asarray(masked_critics(critics, jax.random.key(5)))
    assert masked.shape == rows.shape and masked.dtype == np.uint32
    fixed = np.round(rows * 2.0**FRACTION_BITS).astype(np.int64)
    for k in range(3):
        # What the aggregator receives from owner k: not its critic, and uncorrelated with every owner's.
        received = masked[k].view(np.int32).astype(np.float64)
        assert np.mean(received == fixed[k]) < 1e-3
        for j in range(3):
            assert abs(np.corrcoef(received, rows[j])[0, 1]) < 0.05
    np.testing.assert_array_equal(np.asarray(pair_masks(jax.random.key(5), 3, 7)).sum(axis=0, dtype=np.uint32), 0)
    mean = np.asarray(unmasked_mean(jnp.asarray(masked)))
    np.testing.assert_allclose(mean, rows.mean(axis=0), rtol=0, atol=2.0 ** -(FRACTION_BITS + 1) + 1e-7)
    # Other masks, the same sum to the bit: the masks cancel exactly.
    again = np.asarray(unmasked_mean(masked_critics(critics, jax.random.key(6))))
    np.testing.assert_array_equal(again, mean)
    out = secure_mean(critics, jax.random.key(5))
    for k in range(3):  # every owner keeps that mean
        kept = ravel_pytree(jax.tree_util.tree_map(lambda x, k=k: x[k], out))[0]
        np.testing.assert_array_equal(np.asarray(kept), mean)


def test_norm_bounding_clips_every_update_to_the_median_length_before_the_mean():
    stacked, honest = _critics(3, poisoned=True)
    reference = jax.tree_util.tree_map(lambda x: 0.9 * x, honest)  # the last aggregate
    rows = np.stack(
        [np.asarray(ravel_pytree(jax.tree_util.tree_map(lambda x, k=k: x[k], stacked))[0]) for k in range(3)]
    )
    centre = np.asarray(ravel_pytree(reference)[0])
    lengths = np.linalg.norm(rows - centre, axis=1)
    clipped = centre + (rows - centre) * np.minimum(1.0, np.median(lengths) / lengths)[:, None]
    out = ravel_pytree(jax.tree_util.tree_map(lambda x: x[1], _aggregate("norm_bounded", stacked, reference)))[0]
    np.testing.assert_allclose(np.asarray(out), clipped.mean(axis=0), rtol=1e-5, atol=1e-6)
    # The poisoned owner's update, ten times an honest critic's length, counts with the median length only.
    assert np.linalg.norm(np.asarray(out) - centre) <= np.median(lengths) * (1 + 1e-5)
