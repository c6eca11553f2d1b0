"""Seeds in one program (``jaxmg.rl.seeds``): seed k of the vmapped, chunked run is the single-seed run with
the same key, in every method."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jaxmg.rl.sac import SACConfig
from jaxmg.rl.seeds import SeedTrainer, chunk_returns, make_train, seed_keys, select_seed, state_bytes, train_seeds
from jaxmg.rl.trainer import MODES, SolveFailureError, TrainConfig, Trainer


def tiny(mode: str, **changes) -> TrainConfig:
    """4 envs, 50 iterations: 20 of random actions, then 2 updates each, an aggregation every 2 from 4."""
    values = dict(
        n_envs=4,
        total_env_steps=4 * 50,
        updates_per_iteration=2,
        random_env_steps=4 * 20,
        fed_start=4,
        fed_every=2,
        sac=SACConfig(batch_size=32),
    )
    return TrainConfig(**{**MODES[mode], **values, **changes})


def leaves(tree) -> list[np.ndarray]:
    return [
        np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
        for x in jax.tree_util.tree_leaves(tree)
    ]


def assert_close_to_rounding(a: np.ndarray, b: np.ndarray) -> None:
    """Equal to float32 rounding as training amplifies it: weights move by at most ~lr per update, and a
    weight whose gradient rounding flips (Adam normalises near-zero gradients; a ReLU kink flips for a
    sample) moves by ~lr, so after a few updates everything agrees to 1e-3 (a different key would not)."""
    np.testing.assert_allclose(a, b, rtol=1e-2, atol=1e-3)


def test_seed_keys_are_the_single_seed_keys():
    keys = seed_keys([0, 3, 7])
    for k, seed in enumerate((0, 3, 7)):
        np.testing.assert_array_equal(jax.random.key_data(keys[k]), jax.random.key_data(jax.random.key(seed)))


@pytest.mark.slow
# Both modes before a release (long), to keep the CI script in budget; the seeds' path stays in CI through the
# failing-seed test.
@pytest.mark.parametrize(
    "mode", [pytest.param("fed", marks=pytest.mark.long), pytest.param("centralized", marks=pytest.mark.long)]
)
def test_seed_k_of_the_vmapped_chunked_run_is_the_single_seed_run(env_and_params, mode):
    env, params = env_and_params
    trainer = Trainer(env, tiny(mode))
    seeds = [0, 5, 2]
    run = SeedTrainer(trainer, params)
    batched = run.init(seed_keys(seeds))
    singles = [trainer.init(jax.random.key(s), params) for s in seeds]
    for k, single in enumerate(singles):
        for a, b in zip(leaves(select_seed(batched, k)), leaves(single), strict=True):
            np.testing.assert_array_equal(a, b)
    single_run = jax.jit(trainer.run, static_argnums=2)
    # The 20 random-action iterations: keys, counters and episodes bit for bit, the environments, buffer and
    # statistics to float32 rounding (the batched kernels round differently: ~1 ulp in a voltage).
    batched, metrics = run.run(batched, 20)
    stepped = [single_run(s, params, 20) for s in singles]
    for k, (single, single_metrics) in enumerate(stepped):
        for a, b in zip(leaves(select_seed(batched, k)), leaves(single), strict=True):
            if np.issubdtype(a.dtype, np.floating):
                np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-5)
            else:
                np.testing.assert_array_equal(a, b)
        for name in ("finished_return", "finished_episodes", "nonconverged"):
            np.testing.assert_array_equal(getattr(metrics, name)[k], getattr(single_metrics, name))
        np.testing.assert_allclose(metrics.critic_loss[k], single_metrics.critic_loss, rtol=1e-3, atol=1e-5)
    # 4 learning iterations (8 updates, aggregations in FedSAC): equal to float32 rounding as training
    # amplifies it (Adam normalises near-zero gradients; a ReLU kink flips for a sample). (Left to run
    # longer, the rounding grows as in any SGD run fed back through its own actions: ~3e-3 in the actions
    # after 60 updates.)
    batched, metrics = run.run(batched, 4)
    stepped = [single_run(s, params, 4) for s, _ in stepped]
    for k, (single, single_metrics) in enumerate(stepped):
        for a, b in zip(leaves(select_seed(metrics, k)), leaves(single_metrics), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-2, atol=1e-4)  # losses: differences of large terms
        for a, b in zip(leaves(select_seed(batched, k)), leaves(single), strict=True):
            assert_close_to_rounding(a, b)
    assert np.asarray(batched.updates).tolist() == [8, 8, 8] and run.compile_s > 0.0
    # Different seeds learn different agents.
    actor = jax.tree_util.tree_leaves(batched.agents.actor)[0]
    assert not np.allclose(np.asarray(actor[0]), np.asarray(actor[1]))


@pytest.mark.slow
@pytest.mark.long  # out of CI's slow tier to keep the CI script in budget; `pytest -m long` runs it
def test_train_seeds_logs_every_chunk_and_equals_the_pure_train_function(env_and_params):
    env, params = env_and_params
    trainer = Trainer(env, tiny("decentralized"))
    done = []
    result = train_seeds(trainer, params, [1, 4], chunk=20, progress=done.append)
    assert done == [20, 20, 10] and result.env_steps == [80, 160, 200]
    assert result.returns.shape == (3, 2, 3) and result.nonconverged.shape == (3, 2)
    # 40-step episodes: they end in the second chunk only (iteration 40), the others log NaN.
    assert np.all(np.isfinite(result.returns[1])) and np.all(np.isnan(result.returns[[0, 2]]))
    assert np.all(result.returns[1] < 0.0) and np.all(result.nonconverged == 0.0)
    assert result.compile_s > 0.0 and result.run_s > 0.0
    # The whole run as one pure function, vmapped over the same keys, in one program (XLA fuses a 50-long
    # scan otherwise than 20-long ones: equal to rounding as training amplifies it).
    state, metrics = jax.jit(jax.vmap(make_train(trainer, params)))(seed_keys([1, 4]))
    for a, b in zip(leaves(result.state.agents), leaves(state.agents), strict=True):
        assert_close_to_rounding(a, b)
    # The second chunk's logged returns are the mean return of the episodes that ended in its 20 iterations.
    second = jax.tree_util.tree_map(lambda x: x[:, 20:40], metrics)
    np.testing.assert_allclose(result.returns[1], chunk_returns(second), rtol=1e-4)


def test_chunk_returns_are_nan_where_no_episode_ended():
    from jaxmg.rl.trainer import IterationMetrics

    zeros = np.zeros((2, 3, 1))
    metrics = IterationMetrics(
        finished_return=np.array([[[-2.0], [0.0], [-4.0]], [[0.0], [0.0], [0.0]]]),
        finished_episodes=np.array([[2.0, 0.0, 2.0], [0.0, 0.0, 0.0]]),
        critic_loss=zeros,
        actor_loss=zeros,
        alpha=zeros,
        entropy=zeros,
        nonconverged=np.zeros((2, 3)),
    )
    returns = chunk_returns(metrics)
    assert returns[0, 0] == -1.5 and np.isnan(returns[1, 0])


@pytest.mark.slow
@pytest.mark.long  # out of CI's slow tier for its budget; train.fedsac's own stop is in the default tier
def test_a_seed_whose_solves_fail_stops_training_and_is_named(env_and_params):
    import jax.numpy as jnp

    env, params = env_and_params
    broken = params.replace(
        scenarios=params.scenarios.replace(
            dv=jnp.full_like(params.scenarios.dv, jnp.nan), start_s=jnp.zeros_like(params.scenarios.start_s)
        )
    )
    trainer = Trainer(env, tiny("fed", total_env_steps=4 * 3, random_env_steps=4 * 3))
    with pytest.raises(SolveFailureError, match=r"^seed 7: iteration 3: 100\.00%"):
        train_seeds(trainer, broken, [7, 8], chunk=3)


def test_state_bytes_counts_the_replay_buffer(env_and_params):
    env, params = env_and_params
    small, large = (Trainer(env, tiny("fed", total_env_steps=4 * n)) for n in (50, 1050))
    # 1000 more slots of 69 float32 (obs and next obs 3 x 10 each, action 3, reward 3, done 3).
    assert state_bytes(large, params) - state_bytes(small, params) == 4 * 1000 * 69 * 4


def test_the_seeds_score_leaves_out_the_families_out_of_reach_as_the_suite_does():
    from train.seeds import summarize

    baseline = {"a": {"recovery_rate": 0.0}, "b": {"recovery_rate": 0.5}, "pset": {"recovery_rate": 0.0}}
    per_seed = {
        "a": [{"recovery_rate": 1.0, "mean_reward": -1.0}, {"recovery_rate": 0.5, "mean_reward": -2.0}],
        "b": [{"recovery_rate": 1.0, "mean_reward": -1.0}, {"recovery_rate": 0.75, "mean_reward": -2.0}],
        "pset": [{"recovery_rate": 0.0, "mean_reward": 0.0}, {"recovery_rate": 0.0, "mean_reward": 0.0}],
    }
    assert summarize(per_seed, baseline, ["pset"])["normalised_score_per_seed"] == [1.0, 0.5]
    assert summarize(per_seed, baseline)["normalised_score_per_seed"] == pytest.approx([2 / 3, 1 / 3])
