"""Adversarial training against whole-episode attacks (jaxmg.rl.adversarial_training): the attacked environments'
new episodes start with the adversary's newest attack and no others do, the search finds attacks within the
budget that break an untrained policy where the unsearched start does not, and a budget the case lacks is refused
in one line."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.env.adversary import AttackBudget
from jaxmg.env.attacks import AttackSequences
from jaxmg.grid.case import load_case
from jaxmg.rl.adversarial_training import AdversarySettings, TrainingAdversary, started_episodes
from jaxmg.rl.options import ConfigError
from jaxmg.rl.trainer import PRESETS, TrainConfig, make_trainer

SMALL = {**PRESETS["robust"], "n_envs": 4, "total_env_steps": 40, "buffer_size": 64, "random_env_steps": 0}


def _sequences(n: int, value: float) -> AttackSequences:
    """(n,) sequences of 2 steps, 1 GFM, 1 agent, 1 inverter, every entry ``value`` plus its row's index."""
    rows = value + jnp.arange(n, dtype=jnp.float32)
    return AttackSequences(
        v_set=jnp.broadcast_to(rows[:, None, None], (n, 2, 1)),
        p_set=jnp.broadcast_to(rows[:, None, None], (n, 2, 1)),
        sensor=jnp.broadcast_to(rows[:, None, None, None, None], (n, 2, 1, 1, 3)),
    )


def test_a_new_episode_of_an_attacked_environment_starts_with_the_adversarys_newest_attack(env_and_params):
    settings = AdversarySettings(AttackBudget(v_set_pu=0.05), n_attacked=2, every=1, steps=1)
    trainer, params = make_trainer(load_case("ieee123_3mg"), TrainConfig(**SMALL), base=env_and_params)
    scenarios = trainer.training_params(params).scenarios
    reset = scenarios.take(jnp.arange(5))  # what five resets drew
    pool = scenarios.take(jnp.array([0, 0]))
    pool = pool.replace(dv=pool.dv.at[0].set(0.11).at[1].set(0.12))
    adversary = TrainingAdversary(
        scenarios=pool, sequences=_sequences(2, 10.0), recovered=jnp.ones(2, bool), running=_sequences(5, 0.0)
    )
    done = jnp.array([True, False, True, False, True])  # envs 3 and 4 are attacked; 3 runs on, 4 starts anew

    adversary, scenario = started_episodes(settings, adversary, done, reset)

    v_set = np.asarray(adversary.running.v_set[:, 0, 0])
    np.testing.assert_array_equal(v_set, [0.0, 1.0, 2.0, 3.0, 11.0])  # env 4 took the pool's second attack
    np.testing.assert_array_equal(np.asarray(adversary.running.sensor[:, 1, 0, 0]), v_set[:, None] * np.ones(3))
    dv = np.asarray(scenario.dv)
    np.testing.assert_array_equal(dv[:3], np.asarray(reset.dv[:3]))  # the unattacked resets keep their draws
    np.testing.assert_array_equal(dv[3:].max(axis=-1), np.float32([0.11, 0.12]))


def test_a_budget_the_case_lacks_is_refused_in_one_line_naming_the_file_and_its_budgets(env_and_params):
    config = TrainConfig(**SMALL, adversarial_attacks="no_such_budget")
    with pytest.raises(ConfigError) as refused:
        make_trainer(load_case("ieee123_3mg"), config, base=env_and_params)
    message = refused.value.naming({"adversarial_attacks": "--adversarial-attacks"})
    assert "\n" not in message
    assert "--adversarial-attacks 'no_such_budget'" in message
    assert "environment.toml" in message and "drift" in message


@pytest.mark.slow
def test_the_adversary_searches_at_its_iterations_and_its_attacks_break_an_untrained_policy():
    config = TrainConfig(**SMALL, adversarial_attacks="drift", adversarial_share=0.5, adversarial_steps=3)
    trainer, params = make_trainer(load_case("ieee123_3mg"), config)
    assert trainer.adversary is not None and trainer.adversary.n_attacked == 2
    state = trainer.init(jax.random.key(0), params)
    assert state.adversary is not None
    assert bool(np.all(np.asarray(state.adversary.sequences.v_set) == 0.0))  # nothing searched yet
    # Every episode ends at this iteration's step, so every env starts a new one.
    last = trainer.env.config.episode_steps - 1
    state = state.replace(env_state=state.env_state.replace(time_step=jnp.full_like(state.env_state.time_step, last)))

    new, _ = jax.jit(trainer.iterate)(state, params)

    adversary = new.adversary
    budget = trainer.adversary.budget
    v_set = np.asarray(adversary.sequences.v_set)
    assert np.abs(v_set).max() <= budget.v_set_pu + 1e-7
    step_limit = budget.rate_pu_per_s * trainer.env.config.control_interval_s
    assert np.abs(np.diff(v_set, axis=1)).max() <= step_limit + 1e-7
    assert np.abs(v_set).max() > 0.5 * budget.v_set_pu  # it attacked
    # An untrained policy does not hold a 5 % drift on its GFM inside the 1 % band.
    assert not np.asarray(adversary.recovered).any()
    running = np.asarray(new.adversary.running.v_set)
    np.testing.assert_array_equal(running[:2], 0.0)  # the unattacked envs carry nothing
    np.testing.assert_array_equal(running[2:], v_set)  # the attacked ones start with the newest attacks
    np.testing.assert_array_equal(np.asarray(new.env_state.scenario.dv[2:]), np.asarray(adversary.scenarios.dv))
    # Between searches the attacks stay.
    again, _ = jax.jit(trainer.iterate)(new, params)
    np.testing.assert_array_equal(np.asarray(again.adversary.sequences.v_set), v_set)


@pytest.mark.slow
@pytest.mark.long  # a whole training command with the search compiled; the slow tier checks the search itself
def test_a_run_with_the_adversary_resumes_exactly_from_a_checkpoint(tmp_path):
    from jaxmg.runs import checkpoint as ckpt
    from train.fedsac import main

    out = tmp_path / "run"
    flags = ["--n-envs", "4", "--total-steps", "80", "--random-steps", "8", "--batch-size", "16"]
    flags += ["--chunk", "5", "--checkpoint-every", "10", "--adversarial-attacks", "drift", "--adversarial-every", "5"]
    assert main([*flags, "--out", str(out)]) == 0
    _, record = ckpt.latest_record(out)
    config = ckpt.config_from_json(record["config"])
    trainer, params = make_trainer(ckpt.recorded_case(record, out), config)
    template = trainer.init(jax.random.key(0), params)
    final = ckpt.restore(out, 20, template)
    resumed, _ = jax.jit(trainer.run, static_argnums=2)(ckpt.restore(out, 10, template), params, 10)

    def data(leaf):
        return jax.random.key_data(leaf) if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key) else leaf

    assert final.adversary is not None and np.abs(np.asarray(final.adversary.sequences.v_set)).max() > 0
    for a, b in zip(jax.tree_util.tree_leaves(final), jax.tree_util.tree_leaves(resumed), strict=True):
        np.testing.assert_array_equal(np.asarray(data(a)), np.asarray(data(b)))
