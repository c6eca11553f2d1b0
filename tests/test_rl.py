"""SAC, the replay buffer, observation statistics, federated averaging and the training loop."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.rl.aggregation import aggregation_round
from jaxmg.rl.aggregators import AGGREGATORS, is_aggregation_step, mean_over_agents
from jaxmg.rl.normalization import init_stats, normalize, update_stats
from jaxmg.rl.replay import Transition, add, init_buffer, sample
from jaxmg.rl.sac import SAC, SACConfig
from jaxmg.rl.trainer import MODES, SolveFailureError, TrainConfig, Trainer, check_solves, nonconverged_share


def _transition(value: float, n: int) -> Transition:
    v = jnp.full((n, 2, 3), value)
    return Transition(obs=v, action=v[..., :1], reward=v[..., 0], next_obs=v + 1, done=jnp.zeros((n, 2)))


def test_replay_buffer_wraps_and_samples_only_filled_slots():
    buffer = init_buffer(5, jax.tree_util.tree_map(lambda x: x[0], _transition(0.0, 1)))
    buffer = add(buffer, _transition(1.0, 3))
    assert int(buffer.size) == 3 and int(buffer.position) == 3
    batch = sample(buffer, jax.random.key(0), 64)
    assert set(np.unique(np.asarray(batch.reward))) == {1.0}
    buffer = add(buffer, _transition(2.0, 4))  # overwrites the two oldest
    assert int(buffer.size) == 5 and int(buffer.position) == 2
    np.testing.assert_array_equal(np.asarray(buffer.data.reward[:, 0]), [2.0, 2.0, 1.0, 2.0, 2.0])
    with pytest.raises(ValueError, match="does not fit"):
        add(buffer, _transition(3.0, 6))


def test_running_stats_match_numpy():
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 0.01, (50, 3, 10)) for _ in range(4)]
    stats = init_stats((3, 10))
    for b in batches:
        stats = update_stats(stats, jnp.asarray(b))
    everything = np.concatenate(batches)
    np.testing.assert_allclose(np.asarray(stats.mean), everything.mean(0), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(stats.m2 / stats.count), everything.var(0), rtol=1e-3)
    z = np.asarray(normalize(stats, jnp.asarray(everything)))
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-2)
    np.testing.assert_allclose(z.std(0), 1.0, atol=1e-2)


def test_a_fedsac_round_averages_only_critics(env_and_params):
    env, _ = env_and_params
    trainer = Trainer(env, _tiny(**MODES["fed"]))
    agents = jax.vmap(trainer.sac.init)(jax.random.split(jax.random.key(0), trainer.n_learners))
    state = trainer.aggregation.init((agents.critic, agents.target_critic))
    averaged, _ = trainer.aggregate(agents, jnp.int32(0), state)
    for name in ("critic", "target_critic"):
        for leaf, original in zip(
            jax.tree_util.tree_leaves(getattr(averaged, name)),
            jax.tree_util.tree_leaves(getattr(agents, name)),
            strict=True,
        ):
            np.testing.assert_array_equal(np.asarray(leaf[0]), np.asarray(leaf[2]))
            np.testing.assert_allclose(np.asarray(leaf[1]), np.asarray(original).mean(0), rtol=1e-6)
    for name in ("actor", "actor_opt", "critic_opt", "log_alpha"):
        for a, b in zip(
            jax.tree_util.tree_leaves(getattr(averaged, name)),
            jax.tree_util.tree_leaves(getattr(agents, name)),
            strict=True,
        ):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    tree = {"w": jnp.arange(6.0).reshape(3, 2)}
    np.testing.assert_array_equal(np.asarray(mean_over_agents(tree)["w"]), [[2.0, 3.0]] * 3)


def test_every_registered_aggregator_maps_stacked_critics_to_their_shapes():
    sac = SAC(SACConfig(), obs_size=4, action_size=1)
    agents = jax.vmap(sac.init)(jax.random.split(jax.random.key(0), 5))  # enough learners for every rule (Krum)
    critics = (agents.critic, agents.target_critic)
    # Traced, not compiled: the shapes are the question here (tests/test_aggregators.py runs the rules).
    for name, rule in AGGREGATORS.items():
        out, state = jax.eval_shape(
            lambda c, s, k, rule=rule: aggregation_round(rule, c, s, k), critics, rule.init(critics), jax.random.key(1)
        )
        assert jax.tree_util.tree_structure(out) == jax.tree_util.tree_structure(critics), name
        for new, old in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(critics), strict=True):
            assert new.shape == old.shape and new.dtype == old.dtype, name
        assert jax.tree_util.tree_structure(state) == jax.tree_util.tree_structure(rule.init(critics)), name
    kept, _ = AGGREGATORS["none"].update(critics, (), jax.random.key(1))
    for new, old in zip(jax.tree_util.tree_leaves(kept), jax.tree_util.tree_leaves(critics), strict=True):
        np.testing.assert_array_equal(np.asarray(new), np.asarray(old))


def test_aggregation_schedule_is_after_100_then_every_10():
    steps = np.arange(1, 141)
    chosen = steps[np.asarray(is_aggregation_step(jnp.asarray(steps), 100, 10))]
    assert chosen.tolist() == [100, 110, 120, 130, 140]


def _bandit_batch(key, sac, n=256):
    obs = jax.random.normal(key, (n, sac.obs_size))
    return obs


@pytest.mark.slow  # in the slow tier to keep the README's test command in budget
def test_sac_learns_a_one_step_bandit():
    """Reward -(a - 0.5)^2 and every step terminal: the deterministic action must approach 0.5."""
    sac = SAC(SACConfig(initial_alpha=0.05), obs_size=2, action_size=1)
    agent = sac.init(jax.random.key(0))

    def step(carry, key):
        agent = carry
        k_obs, k_act, k_upd = jax.random.split(key, 3)
        obs = jax.random.normal(k_obs, (256, 2))
        action = jax.random.uniform(k_act, (256, 1), minval=-1.0, maxval=1.0)
        reward = -((action[:, 0] - 0.5) ** 2)
        batch = Transition(obs=obs, action=action, reward=reward, next_obs=obs, done=jnp.ones(256))
        agent, metrics = sac.update(agent, batch, k_upd, jnp.array(True))
        return agent, metrics["critic_loss"]

    agent, _ = jax.jit(lambda a: jax.lax.scan(step, a, jax.random.split(jax.random.key(1), 4000)))(agent)
    action = sac.act(agent, jnp.zeros((8, 2)), jax.random.key(2), deterministic=True)
    np.testing.assert_allclose(np.asarray(action), 0.5, atol=0.1)


@pytest.mark.slow
def test_single_critic_mode_leaves_the_second_critic_untouched():
    sac = SAC(SACConfig(), obs_size=3, action_size=1)
    agent = sac.init(jax.random.key(0))
    obs = jnp.ones((8, 3))
    batch = Transition(obs=obs, action=jnp.zeros((8, 1)), reward=jnp.ones(8), next_obs=obs, done=jnp.zeros(8))
    updated, _ = sac.update(agent, batch, jax.random.key(1), jnp.array(False))
    for new, old in zip(
        jax.tree_util.tree_leaves(updated.critic), jax.tree_util.tree_leaves(agent.critic), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(new[1]), np.asarray(old[1]))  # head 2 unchanged
        assert not np.array_equal(np.asarray(new[0]), np.asarray(old[0]))


def _tiny(**method) -> TrainConfig:
    """4 envs, 60 iterations: 20 of random actions, then 2 updates each, an aggregation every 2 from 4."""
    return TrainConfig(
        **method,
        n_envs=4,
        total_env_steps=4 * 60,
        updates_per_iteration=2,
        random_env_steps=4 * 20,
        fed_start=4,
        fed_every=2,
        sac=SACConfig(batch_size=32),
    )


# fed in the default tier; decentralized and centralized in the slow one (the ecosystem tests' cost, paid here).
@pytest.mark.parametrize(
    "mode",
    ["fed", pytest.param("decentralized", marks=pytest.mark.slow), pytest.param("centralized", marks=pytest.mark.slow)],
)
def test_training_loop_runs_in_every_mode(env_and_params, mode):
    env, params = env_and_params
    config = _tiny(**MODES[mode])
    trainer = Trainer(env, config)
    state = trainer.init(jax.random.key(0), params)
    state, metrics = jax.jit(trainer.run, static_argnums=2)(state, params, 60)
    assert int(state.iteration) == 60 and int(state.updates) == 2 * 40
    assert int(np.asarray(metrics.finished_episodes).sum()) == 4  # one 40-step episode per env
    assert np.all(np.isfinite(np.asarray(metrics.critic_loss)))
    critic = jax.tree_util.tree_leaves(state.agents.critic)[0]
    actor = jax.tree_util.tree_leaves(state.agents.actor)[0]
    if mode == "fed":  # the last update (80) is an aggregation step
        np.testing.assert_allclose(np.asarray(critic[0]), np.asarray(critic[1]))
        assert not np.allclose(np.asarray(actor[0]), np.asarray(actor[1]))
    elif mode == "decentralized":
        assert not np.allclose(np.asarray(critic[0]), np.asarray(critic[1]))
    else:
        assert critic.shape[0] == 1


@pytest.mark.slow
@pytest.mark.parametrize("aggregator", ["median", "secagg"])
def test_a_robust_or_secure_rule_aggregates_in_the_training_loop(env_and_params, aggregator):
    env, params = env_and_params
    config = _tiny(**{**MODES["fed"], "aggregator": aggregator})
    trainer = Trainer(env, config)
    state, metrics = jax.jit(trainer.run, static_argnums=2)(trainer.init(jax.random.key(0), params), params, 60)
    assert np.all(np.isfinite(np.asarray(metrics.critic_loss)))
    for leaf in jax.tree_util.tree_leaves(state.agents.critic):  # the last update (80) is an aggregation step
        np.testing.assert_array_equal(np.asarray(leaf[0]), np.asarray(leaf[1]))
        np.testing.assert_array_equal(np.asarray(leaf[0]), np.asarray(leaf[2]))


@pytest.mark.slow
@pytest.mark.parametrize(
    "fields",
    [
        {"aggregator": "clipped_secagg", "poisoning": "sign_flip"},
        {"aggregator": "median", "poisoning": "normalized", "poisoned_owner": 2},
        {"aggregator": "secagg", "dp_clip_norm": 0.05, "dp_noise_multiplier": 1.0},
    ],
)
def test_a_compromised_owner_or_private_updates_run_in_the_training_loop(env_and_params, fields):
    env, params = env_and_params
    trainer = Trainer(env, _tiny(**{**MODES["fed"], **fields}))
    state, metrics = jax.jit(trainer.run, static_argnums=2)(trainer.init(jax.random.key(0), params), params, 60)
    assert np.all(np.isfinite(np.asarray(metrics.critic_loss)))
    # The last update (80) is an aggregation step: every owner holds the aggregate, which every transform that
    # reads the last aggregate keeps.
    keeping = [own for own in state.aggregation if jax.tree_util.tree_leaves(own)]
    assert keeping
    for own in keeping:
        for leaf, kept in zip(
            jax.tree_util.tree_leaves(state.agents.critic), jax.tree_util.tree_leaves(own[0]), strict=True
        ):
            np.testing.assert_array_equal(np.asarray(leaf[0]), np.asarray(leaf[2]))
            np.testing.assert_array_equal(np.asarray(leaf[0]), np.asarray(kept))


@pytest.mark.slow  # train.fedsac's own stop is in the default tier (tests/test_train_cli.py)
def test_failed_solves_are_counted_and_past_the_threshold_stop_training(env_and_params):
    env, params = env_and_params
    # Every attack starts at once and is NaN: every solve fails from the first step.
    broken = params.replace(
        scenarios=params.scenarios.replace(
            dv=jnp.full_like(params.scenarios.dv, jnp.nan), start_s=jnp.zeros_like(params.scenarios.start_s)
        )
    )
    config = TrainConfig(n_envs=4, total_env_steps=4 * 3, random_env_steps=4 * 3, sac=SACConfig(batch_size=8))
    trainer = Trainer(env, config)
    state = trainer.init(jax.random.key(0), broken)
    _, metrics = jax.jit(trainer.run, static_argnums=2)(state, broken, 3)
    assert np.asarray(metrics.nonconverged).tolist() == [4, 4, 4]
    assert nonconverged_share(metrics, config.n_envs) == 1.0
    check_solves(0.01, config, 3)  # at the threshold: go on
    with pytest.raises(SolveFailureError, match="did not converge"):
        check_solves(0.011, config, 3)
