"""Validation on training draws (evaluate.selection): its draws are neither training rows nor test draws, a
validation seed on a test seed is refused, and its score is the mean of what it reports."""

from __future__ import annotations

import numpy as np
import pytest

from evaluate.selection import BENIGN, VALIDATION_SEED_OFFSET, validation_scores, validation_seeds, validation_table
from jaxmg.env.controllers import integral_controller, no_control
from jaxmg.env.environment import make
from jaxmg.env.training import load_training_distribution
from jaxmg.errors import DataError
from jaxmg.grid.case import load_case


@pytest.fixture(scope="module")
def case():
    return load_case("ieee123_3mg")


def test_validation_draws_are_neither_the_training_rows_nor_the_test_draws(case):
    env, _ = make(case)
    training = load_training_distribution(case, env.config)
    seeds = validation_seeds(case, env, training)
    test_seeds = {f.attacks.seed for f in env.config.test_families} | {env.config.test_attacks.seed}
    assert set(seeds) == {f.name for f in training.families} | {BENIGN}
    assert not set(seeds.values()) & test_seeds
    assert not set(seeds.values()) & {f.attacks.seed for f in training.families}
    for family in training.families:
        drawn = np.asarray(family.attacks.sample(50, seeds[family.name]).dv)
        trained = np.asarray(family.attacks.sample(family.cases).dv)
        assert not (drawn[:, None, :] == trained[None, :, :]).all(axis=-1).any(), family.name


def test_a_validation_seed_on_a_test_seed_is_refused(edited_case, case):
    env, _ = make(case)
    test_seed = env.config.test_families[0].attacks.seed
    copied = edited_case("seed = 1003\n", f"seed = {test_seed - VALIDATION_SEED_OFFSET}\n", 1)
    env, _ = make(copied)
    with pytest.raises(DataError, match=r"training_families\.ramp\.seed"):
        validation_seeds(copied, env, load_training_distribution(copied, env.config))


@pytest.mark.slow  # 49 s on 2 cores: every validation part, rolled out for two controllers
def test_the_table_judges_every_family_and_the_benign_episodes(case):
    env, params = make(case)
    controllers = {
        "none": (env, params, no_control(env)),
        "integral": (env, params, integral_controller(env, params, gain=0.8)),
    }
    table = validation_table(case, controllers, cases=3)
    training = load_training_distribution(case, env.config)
    assert list(table) == [f.name for f in training.families] + [BENIGN]
    # Without control nothing is ever corrected; the integral controller answers every benign event.
    assert table[BENIGN]["none"]["unnecessary_action_rate"] == 0.0
    assert table[BENIGN]["none"]["mean_abs_correction_pu"] == 0.0
    assert table[BENIGN]["integral"]["mean_abs_correction_pu"] > 0.0
    for family in training.families:
        for row in table[family.name].values():
            assert 0.0 <= row["recovery_rate"] <= 1.0 and np.isfinite(row["mean_reward"])
    scores = validation_scores(table)
    expected = np.mean([table[f.name]["none"]["recovery_rate"] for f in training.families] + [1.0])
    assert scores["none"] == pytest.approx(expected)
