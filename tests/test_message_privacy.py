"""Differential privacy of the learned messages (jaxmg.rl.message_privacy): the mechanism's clipping and noise,
the accounting of a reading's releases over a run against the Gaussian mechanism's closed-form RDP bound, the
noise that a budget asks for, and the refusals."""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.grid.case import load_case
from jaxmg.rl.message_privacy import (
    ReleaseSchedule,
    deployed_epsilon,
    noise_multiplier_for,
    privatize,
    training_epsilon,
)
from jaxmg.rl.options import ConfigError
from jaxmg.rl.replay import Transition
from jaxmg.rl.trainer import (
    PRESETS,
    IterationMetrics,
    NonFiniteLearningError,
    TrainConfig,
    check_finite,
    make_trainer,
)

DELTA = 1e-5
SMALL = {**PRESETS["robust"], "n_envs": 4, "total_env_steps": 40, "buffer_size": 64, "message_size": 4}


@pytest.fixture(scope="module")
def private():
    """A small trainer whose owners send clipped, noised 4-entry messages, its params and initial state."""
    config = TrainConfig(**SMALL, message_dp_clip_norm=0.5, message_dp_noise_multiplier=1.0)
    trainer, params = make_trainer(load_case("ieee123_3mg"), config)
    return trainer, params, trainer.init(jax.random.key(0), params)


def _gaussian_rdp_epsilon(noise_multiplier: float, releases: float, delta: float) -> float:
    """The classic bound of ``releases`` Gaussian releases: RDP ``alpha releases / (2 z^2)`` at every order,
    converted by ``eps = rdp + log(1/delta) / (alpha - 1)`` (Mironov 2017), minimised over a fine grid."""
    alphas = np.linspace(1.01, 512.0, 200_000)
    return float(np.min(alphas * releases / (2 * noise_multiplier**2) + math.log(1 / delta) / (alphas - 1)))


def test_a_sent_message_is_clipped_to_the_norm_and_carries_noise_of_twice_the_norm_times_the_multiplier():
    messages = jnp.asarray([[3.0, 4.0], [0.3, 0.4]])  # norms 5 and 0.5
    np.testing.assert_allclose(privatize(messages, jax.random.key(0), 1.0, 0.0), [[0.6, 0.8], [0.3, 0.4]], rtol=1e-6)
    many = jnp.broadcast_to(messages[1], (200_000, 2))
    noisy = privatize(many, jax.random.key(1), 0.5, 3.0)
    np.testing.assert_allclose(np.mean(noisy, axis=0), [0.3, 0.4], atol=0.03)
    np.testing.assert_allclose(np.std(noisy, axis=0), [3.0, 3.0], rtol=0.01)  # 3 x 2 x 0.5


def test_a_deployed_reading_spends_at_most_the_gaussian_mechanisms_closed_form_bound_of_its_two_releases():
    for z in (0.8, 2.0, 8.0):
        epsilon = deployed_epsilon(z, DELTA)
        assert 0 < epsilon <= _gaussian_rdp_epsilon(z, 2, DELTA) * (1 + 1e-6)
    assert deployed_epsilon(0.0, DELTA) == math.inf


def test_a_run_that_samples_every_transition_every_step_spends_what_unsampled_releases_would():
    # A buffer no larger than a third of a batch: the reading's transitions are in every batch (rate 1), so each
    # update is two plain Gaussian releases, and the run is 2 + 2 x updates of them.
    always = ReleaseSchedule(
        n_envs=4, exploring_iterations=2, iterations=12, updates_per_iteration=3, batch_size=32, capacity=8
    )
    assert always.sampling_rates() == [(1.0, 30)]
    for z in (4.0, 20.0):
        releases = 2 + 2 * 30
        assert training_epsilon(z, always, DELTA) <= _gaussian_rdp_epsilon(z, releases, DELTA) * (1 + 1e-6)
        assert training_epsilon(z, always, DELTA) >= 0.8 * _gaussian_rdp_epsilon(z, releases, DELTA)


def test_sampling_amplifies_privacy_and_a_longer_run_spends_more():
    def schedule(iterations: int) -> ReleaseSchedule:
        return ReleaseSchedule(
            n_envs=256,
            exploring_iterations=40,
            iterations=iterations,
            updates_per_iteration=4,
            batch_size=256,
            capacity=10**6,
        )

    rates = schedule(585).sampling_rates()
    assert sum(updates for _, updates in rates) == (585 - 40) * 4
    assert rates[0][0] == pytest.approx(3 * 256 / (256 * 41))  # the first learning iteration's, the highest
    assert all(later < earlier for (earlier, _), (later, _) in itertools.pairwise(rates))
    short, long = training_epsilon(2.0, schedule(80), DELTA), training_epsilon(2.0, schedule(160), DELTA)
    assert short < long < _gaussian_rdp_epsilon(2.0, 2 + 2 * (160 - 40) * 4, DELTA)


def test_the_noise_for_a_budget_is_the_smallest_that_keeps_it():
    schedule = ReleaseSchedule(  # one bin of rate 1: plain Gaussian releases, quick to account
        n_envs=4, exploring_iterations=2, iterations=12, updates_per_iteration=3, batch_size=32, capacity=8
    )
    for epsilon in (1.0, 8.0):
        z = noise_multiplier_for(epsilon, schedule, DELTA)
        assert training_epsilon(z, schedule, DELTA) <= epsilon < training_epsilon(z / 1.011, schedule, DELTA)
    with pytest.raises(ValueError, match="epsilon"):
        noise_multiplier_for(0.0, schedule, DELTA)
    with pytest.raises(ValueError, match="needs a noise multiplier above"):
        noise_multiplier_for(1e-9, schedule, DELTA)


def test_with_privacy_the_messages_heard_are_noised_and_the_config_refuses_noise_without_a_clip(private):
    trainer, _, state = private
    small = SMALL
    obs = state.obs[:1]

    def heard(key):
        return np.asarray(trainer.hear(state.agents.encoder, obs, key, trainer.training_channel))[..., -5:-1]

    assert not np.allclose(heard(jax.random.key(1)), heard(jax.random.key(2)))  # fresh noise for every message
    with pytest.raises(ConfigError):
        TrainConfig(**small, message_dp_noise_multiplier=1.0)
    with pytest.raises(ConfigError):
        TrainConfig(**{**small, "message_size": 0}, message_dp_clip_norm=1.0)


def test_the_train_command_picks_the_noise_for_a_budget_and_refuses_both(tmp_path, capsys):
    from train.fedsac import main, parse_args

    tiny = ["--n-envs", "4", "--total-steps", "80", "--random-steps", "40", "--batch-size", "16", "--buffer-size", "8"]
    tiny += ["--message-size", "2", "--message-dp-clip-norm", "1", "--out", str(tmp_path / "run")]
    args = parse_args([*tiny, "--message-epsilon", "4"])
    from train.fedsac import config_from_args

    config = config_from_args(args)
    assert training_epsilon(config.message_dp_noise_multiplier, config.release_schedule, 1e-5) <= 4.0
    assert main([*tiny, "--message-epsilon", "4", "--message-dp-noise-multiplier", "2"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert err == ["error: --message-epsilon sets --message-dp-noise-multiplier: give one of them"]


@pytest.mark.slow
def test_messages_of_readings_at_their_steady_state_train_with_finite_losses_under_privacy(private):
    # A reading at its steady state is exactly 0 in band units, and so is a fresh encoder's message of it: the
    # clip's norm must still have a finite gradient there.
    trainer, _, state = private
    zeros = jnp.zeros((8, *state.obs.shape[1:]))
    batch = Transition(
        obs=zeros, action=jnp.zeros((8, 3, 1)), reward=jnp.zeros((8, 3)), next_obs=zeros, done=jnp.zeros((8, 3))
    )
    keys = jax.random.split(jax.random.key(1), 3)
    agents, metrics = trainer.update_with_messages(state.agents, batch, keys, jnp.asarray(True), jax.random.key(2))
    assert all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree_util.tree_leaves((agents, metrics)))


def test_a_loss_that_is_not_finite_stops_training_naming_the_iteration_and_the_owner():
    finite = jnp.ones((5, 3))
    metrics = IterationMetrics(
        finished_return=finite, finished_episodes=jnp.ones(5), critic_loss=finite.at[3, 1].set(jnp.nan),
        actor_loss=finite, alpha=finite, entropy=finite, nonconverged=jnp.zeros(5),
    )  # fmt: skip
    with pytest.raises(NonFiniteLearningError, match=r"^iteration 19: the critic loss of MG2 is not finite"):
        check_finite(metrics, 20, ("MG1", "MG2", "MG3"))
    check_finite(metrics.replace(critic_loss=finite), 20, ("MG1", "MG2", "MG3"))  # finite: nothing raised
