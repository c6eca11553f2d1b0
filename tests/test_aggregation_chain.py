"""The aggregation chain: steps compose and keep their own state, a config's chain is the composition it names
(its poisoning, clipping and noise, then its rule, each drawing from its own key stream), and the rules'
properties over the owners (order invariance, a poisoned owner's bounded influence); and checkpoints of the train
state's earlier layouts restore into today's."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.flatten_util import ravel_pytree

from jaxmg.rl import poisoning
from jaxmg.rl.aggregation import aggregation_round, chain, first_owner, owners_mean, reference_transform
from jaxmg.rl.aggregators import (
    AGGREGATORS,
    aggregation_chain,
    centered_clip,
    clipped_secure_mean,
    coordinate_median,
    geometric_median,
    mean_over_agents,
    rule,
    trimmed_mean,
)
from jaxmg.rl.secure_aggregation import secure_mean
from jaxmg.rl.trainer import TrainConfig


def _critic(key: jax.Array, owners: int) -> dict:
    first, second = jax.random.split(key)
    return {"b": jax.random.normal(first, (owners, 2)), "w": jax.random.normal(second, (owners, 3, 4))}


def _critics(seed: int, owners: int = 3) -> tuple[dict, dict]:
    """A critic and a target critic of ``owners`` owners: small two-leaf pytrees."""
    first, second = jax.random.split(jax.random.key(seed))
    return _critic(first, owners), _critic(second, owners)


def _assert_equal(a, b) -> None:
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_chain_runs_its_steps_in_order_and_every_step_that_keeps_the_last_aggregate_records_it():
    critics = _critics(0)
    centred = reference_transform(
        lambda stacked, reference, key: jax.tree_util.tree_map(lambda x, r: x - r, stacked, reference)
    )
    transform = chain(centred, rule(mean_over_agents))
    state = transform.init(critics)
    _assert_equal(state, (owners_mean(critics), ()))
    aggregate, state = aggregation_round(transform, critics, state, jax.random.key(0))
    expected = tuple(
        mean_over_agents(jax.tree_util.tree_map(lambda x, r: x - r, c, m))
        for c, m in zip(critics, owners_mean(critics), strict=True)
    )
    _assert_equal(aggregate, expected)
    _assert_equal(state, (first_owner(aggregate), ()))


# The rules by name, each written as the plain function of one stacked critic, its key and the last aggregate.
_RULES = {
    "mean": lambda c, key, reference: mean_over_agents(c),
    "median": lambda c, key, reference: coordinate_median(c),
    "trimmed": lambda c, key, reference: trimmed_mean(c),
    "geometric_median": lambda c, key, reference: geometric_median(c),
    "centered_clip": lambda c, key, reference: centered_clip(c),
    "secagg": lambda c, key, reference: secure_mean(c, key),
    "clipped_secagg": lambda c, key, reference: clipped_secure_mean(c, reference, key),
}


def _composed(config: TrainConfig, critics, reference, stale, key):
    """The aggregation of ``config`` written out: critic k's poisoning draws from fold_in(key, 2 + k), its noise
    from fold_in(key, 4 + k) after clipping to the last aggregate (one expression), its rule from fold_in(key, k)."""
    owner, out = config.poisoned_owner, []
    for k, (stacked, last) in enumerate(zip(critics, reference, strict=True)):
        if config.poisoning == "sign_flip":
            stacked = poisoning.sign_flip(stacked, last, owner)
        elif config.poisoning == "normalized":
            stacked = poisoning.normalized(stacked, last, owner)
        elif config.poisoning == "gaussian":
            stacked = poisoning.gaussian(stacked, owner, jax.random.fold_in(key, 2 + k))
        elif config.poisoning == "stale":
            stacked = jax.tree_util.tree_map(lambda x, s: x.at[owner].set(s), stacked, stale[k])
        if config.dp_clip_norm > 0:
            rows = jax.vmap(lambda agent: ravel_pytree(agent)[0])(stacked)
            centre, unravel = ravel_pytree(last)
            updates = rows - centre
            lengths = jnp.linalg.norm(updates, axis=1, keepdims=True)
            clipped = updates * jnp.minimum(1.0, config.dp_clip_norm / jnp.maximum(lengths, 1e-12))
            scale = config.dp_noise_multiplier * config.dp_clip_norm / jnp.sqrt(rows.shape[0])
            noise = scale * jax.random.normal(jax.random.fold_in(key, 4 + k), rows.shape, rows.dtype)
            stacked = jax.vmap(unravel)(centre + clipped + noise)
        out.append(_RULES[config.aggregator](stacked, jax.random.fold_in(key, k), last))
    return tuple(out)


@pytest.mark.parametrize(
    "fields",
    [
        {"aggregator": "clipped_secagg", "poisoning": "sign_flip"},
        {"aggregator": "median", "poisoning": "normalized", "poisoned_owner": 2},
        {"aggregator": "trimmed", "poisoning": "gaussian", "poisoned_owner": 1},
        {"aggregator": "centered_clip", "poisoning": "stale"},
        {"aggregator": "mean", "poisoning": "sign_flip", "dp_clip_norm": 0.5, "dp_noise_multiplier": 1.0},
        {"aggregator": "secagg", "dp_clip_norm": 0.5},
        {"aggregator": "geometric_median"},
    ],
)
def test_a_configs_chain_is_its_poisoning_clipping_noise_and_rule_composed_with_their_own_keys(fields):
    config = TrainConfig(**fields)
    critics, stale = _critics(1), first_owner(_critics(2))
    reference = tuple(jax.tree_util.tree_map(lambda x: 0.9 * x, m) for m in owners_mean(critics))
    transform = aggregation_chain(config, lambda: stale)
    # The state after a round that aggregated to ``reference``: every step that keeps the last aggregate holds it.
    last = tuple(
        jax.tree_util.tree_map(lambda r, x: jnp.broadcast_to(r, x.shape), r, c)
        for r, c in zip(reference, critics, strict=True)
    )
    state = transform.record(transform.init(critics), last)
    keeps = config.poisoning in ("sign_flip", "normalized") or config.dp_clip_norm > 0
    assert bool(jax.tree_util.tree_leaves(state)) == (keeps or config.aggregator == "clipped_secagg")
    key = jax.random.key(7)
    aggregate, state = aggregation_round(transform, critics, state, key)
    _assert_equal(aggregate, _composed(config, critics, reference, stale, key))
    for own in state:
        if jax.tree_util.tree_leaves(own):
            _assert_equal(own, first_owner(aggregate))


ORDER_INVARIANT = ("mean", "median", "trimmed", "geometric_median", "centered_clip", "secagg")
EXACT_UNDER_PERMUTATION = ("median", "trimmed", "secagg")  # sorts and an integer sum: no rounding depends on order
_JITTED: dict = {}


def _aggregate(name: str, critic: dict) -> dict:
    """Rule ``name`` on one stacked critic (jitted once per rule and shape); every owner's row is the aggregate."""
    if name not in _JITTED:
        transform = AGGREGATORS[name]
        _JITTED[name] = jax.jit(lambda c: transform.update((c,), (), jax.random.key(3))[0][0])
    return _JITTED[name](critic)


@pytest.mark.parametrize("name", ORDER_INVARIANT)
@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**16), order=st.permutations(list(range(5))))
def test_an_order_invariant_rule_gives_the_same_aggregate_for_any_order_of_the_owners(name, seed, order):
    critic = _critic(jax.random.key(seed), 5)
    permuted = jax.tree_util.tree_map(lambda x: x[jnp.asarray(order)], critic)
    straight, shuffled = _aggregate(name, critic), _aggregate(name, permuted)
    for a, b in zip(jax.tree_util.tree_leaves(straight), jax.tree_util.tree_leaves(shuffled), strict=True):
        if name in EXACT_UNDER_PERMUTATION:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        else:
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


# With owners h1, h2 honest and a third anywhere, the aggregate lies within FACTOR * d of the honest midpoint
# m = (h1 + h2) / 2, d = |h1 - h2|, however far the third is:
# - median, trimmed mean (of three, one dropped from each end: the median): every coordinate lies between the two
#   honest values, so the aggregate lies in their box, every point of which is within its half-diagonal d / 2 of m;
# - centered clipping: the centre (the coordinate median) is in that box, within d / 2 of m; the radius, the median
#   of three deviation lengths, is at most the longer honest one, itself at most the box's diagonal d; every
#   clipped deviation is at most the radius long, so their mean moves the centre by at most d: 3 d / 2 in all;
# - geometric median (Weiszfeld's iterations from the coordinate median p0): the iterations never increase the
#   summed distance f, and any p with f(p) <= f(p0) has, by the triangle inequality, |p - h1| + |p - h2| <=
#   |p0 - h1| + |p0 - h2| + |p - p0| <= sqrt(2) d + |p - m| + d / 2, while 2 |p - m| <= |p - h1| + |p - h2|:
#   |p - m| <= (sqrt(2) + 1 / 2) d < 2 d.
FACTOR = {"median": 0.5, "trimmed": 0.5, "centered_clip": 1.5, "geometric_median": 2.0}


@pytest.mark.parametrize("name", sorted(FACTOR))
@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    spread=st.floats(0.01, 1.0),
    log_distance=st.floats(-2.0, 6.0),
    liar=st.integers(0, 2),
)
def test_one_owner_of_three_moves_a_robust_rule_by_at_most_the_honest_spread(name, seed, spread, log_distance, liar):
    keys = jax.random.split(jax.random.key(seed), 4)
    centre = _critic(keys[0], 1)
    honest = [jax.tree_util.tree_map(lambda c, e: c + spread * e, centre, _critic(k, 1)) for k in keys[1:3]]
    liar_critic = jax.tree_util.tree_map(lambda c, e: c + 10.0**log_distance * e, centre, _critic(keys[3], 1))
    owners = [*honest]
    owners.insert(liar, liar_critic)
    stacked = jax.tree_util.tree_map(lambda *rows: jnp.concatenate(rows), *owners)
    aggregate = ravel_pytree(jax.tree_util.tree_map(lambda x: x[0], _aggregate(name, stacked)))[0]
    h1, h2 = (ravel_pytree(jax.tree_util.tree_map(lambda x: x[0], h))[0] for h in honest)
    d = float(jnp.linalg.norm(h1 - h2))
    moved = float(jnp.linalg.norm(aggregate - (h1 + h2) / 2))
    assert moved <= FACTOR[name] * d * (1 + 1e-4) + 1e-5


def _write_checkpoint(folder, tree) -> None:
    """``tree`` as checkpoint 1's train state (orbax writes a dict as it writes the train state's fields)."""
    import orbax.checkpoint as ocp

    checkpoints = ocp.CheckpointManager(folder / "checkpoints", options=ocp.CheckpointManagerOptions(create=True))
    checkpoints.save(1, args=ocp.args.Composite(state=ocp.args.StandardSave(tree)))
    checkpoints.wait_until_finished()
    checkpoints.close()


def test_a_checkpoint_with_the_last_aggregate_as_a_field_of_the_train_state_restores_into_the_chain(
    env_and_params, tmp_path
):
    from jaxmg.rl.sac import SACConfig
    from jaxmg.rl.trainer import Trainer
    from jaxmg.runs import checkpoint as ckpt

    env, params = env_and_params
    # Three readings of the voltages: orbax writes no zero-size array (a single reading keeps none of the past
    # ones), and this writer, unlike checkpoint.save, does not leave them out.
    env = dataclasses.replace(env, config=dataclasses.replace(env.config, observation_history=3))
    tiny = {"n_envs": 4, "total_env_steps": 8, "random_env_steps": 8, "sac": SACConfig(batch_size=8)}
    tiny["observation_history"] = 3

    reading = Trainer(env, TrainConfig(**tiny, aggregator="clipped_secagg", poisoning="sign_flip")).init(
        jax.random.key(0), params
    )
    fields = {name: getattr(reading, name) for name in reading.__dataclass_fields__ if name != "aggregation"}
    last = jax.tree_util.tree_map(lambda x: x + 1.0, reading.aggregation[0])
    _write_checkpoint(tmp_path / "reading", {**fields, "last_aggregate": last})
    restored = ckpt.restore(tmp_path / "reading", 1, reading)
    _assert_equal(restored.aggregation, (last, last))  # the poisoning's and the rule's
    _assert_equal(restored.agents, reading.agents)

    critics = (reading.agents.critic, reading.agents.target_critic)
    plain = reading.replace(aggregation=Trainer(env, TrainConfig(**tiny)).aggregation.init(critics))  # the mean's
    fields = {name: getattr(plain, name) for name in plain.__dataclass_fields__ if name != "aggregation"}
    _write_checkpoint(tmp_path / "plain", fields)
    _assert_equal(ckpt.restore(tmp_path / "plain", 1, plain), plain)
    with pytest.raises(ckpt.CheckpointError) as refused:
        ckpt.restore(tmp_path / "reading", 1, plain)
    assert "`last_aggregate` field" in str(refused.value) and "\n" not in str(refused.value)


def test_a_checkpoint_whose_links_keep_no_heard_corrections_restores_with_nothing_heard(env_and_params, tmp_path):
    from jaxmg.rl.sac import SACConfig
    from jaxmg.rl.trainer import Trainer
    from jaxmg.runs import checkpoint as ckpt

    env, params = env_and_params
    env = dataclasses.replace(env, config=dataclasses.replace(env.config, observation_history=3))  # as above
    tiny = {"n_envs": 4, "total_env_steps": 8, "random_env_steps": 8, "sac": SACConfig(batch_size=8)}
    state = Trainer(env, TrainConfig(**tiny, observation_history=3)).init(jax.random.key(0), params)
    link = state.env_state.link
    state = state.replace(env_state=state.env_state.replace(link=link.replace(sent=link.sent + 0.25)))
    fields = {name: getattr(state, name) for name in state.__dataclass_fields__}
    env_fields = {name: getattr(state.env_state, name) for name in state.env_state.__dataclass_fields__}
    fields["env_state"] = {**env_fields, "link": {"sent": state.env_state.link.sent, "applied": link.applied}}
    _write_checkpoint(tmp_path / "before", fields)
    restored = ckpt.restore(tmp_path / "before", 1, state)
    _assert_equal(restored, state)  # the sent corrections as written, nothing heard (the template's zeros)
    assert not np.any(np.asarray(restored.env_state.link.heard))
