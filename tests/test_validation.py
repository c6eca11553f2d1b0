"""Validation on training draws (evaluate.selection): its draws are neither training rows nor test draws, a
validation seed on a test seed is refused, and its score is the mean of what it reports; the suite's draws
(--draws suite) are the suite's families from seeds of their own, and so are the confirmation draws
(evaluate.benchmark --draws confirmation), from seeds no other draw uses."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from evaluate.draws import (
    BENIGN,
    CONFIRMATION_SEED_OFFSET,
    VALIDATION_SEED_OFFSET,
    confirmation_families,
    suite_seeds,
    validation_seeds,
)
from evaluate.selection import suite_parts, validation_scores, validation_table
from jaxmg.env.controllers import integral_controller, no_control
from jaxmg.env.environment import make
from jaxmg.env.events import load_benign_families
from jaxmg.env.training import load_training_distribution
from jaxmg.errors import DataError
from jaxmg.grid.case import load_case
from jaxmg.runs.suite import out_of_vset_reach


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


@pytest.mark.parametrize(
    ("seed_line", "field", "seeds"),
    [
        ("seed = 1003\n", r"training_families\.ramp\.seed", "training"),
        ("seed = 20261240\n", r"benign_families\.load_step\.seed", "suite"),
    ],
)
def test_a_validation_seed_on_a_test_seed_is_refused(edited_case, case, seed_line, field, seeds):
    env, _ = make(case)
    test_seed = env.config.test_families[1].attacks.seed
    # The family's validation seed would be that test family's test seed.
    copied = edited_case(seed_line, f"seed = {test_seed - VALIDATION_SEED_OFFSET}\n", 1)
    env, _ = make(copied)
    with pytest.raises(DataError, match=field):
        if seeds == "training":
            validation_seeds(copied, env, load_training_distribution(copied, env.config))
        else:
            suite_seeds(copied, env)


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


def test_suite_draws_are_the_suite_families_from_seeds_of_their_own(case):
    env, _ = make(case)
    parts = {part.name: part for part in suite_parts(case, env, cases=20)}
    reached = [f for f in env.config.test_families if not out_of_vset_reach(f)]
    benign = load_benign_families(case)
    assert list(parts) == [f.name for f in reached] + [f.name for f in benign]
    seeds = suite_seeds(case, env)
    assert not set(seeds.values()) & (
        {f.attacks.seed for f in env.config.test_families} | {f.events.seed for f in benign}
    )
    for family in reached:
        part = parts[family.name]
        drawn, tested = np.asarray(part.scenarios.dv), np.asarray(family.attacks.sample(20).dv)
        assert not (drawn[:, None, :] == tested[None, :, :]).all(axis=-1).any(), family.name
        low, high = family.attacks.dv_magnitude
        magnitude = np.abs(drawn).max(axis=-1)
        assert np.all((magnitude >= low - 1e-7) & (magnitude <= high + 1e-7)), family.name
        assert not part.benign
    # Each family's own faults, on every episode and owner.
    noisy = parts["noise_0p5"].faults.meters.noise_std
    assert np.asarray(noisy).shape == (20, env.n_agents) and np.all(np.asarray(noisy) == np.float32(0.005))
    assert np.all(np.asarray(parts["shipped"].faults.meters.noise_std) == 0.0)
    for family in benign:
        part = parts[family.name]
        assert part.benign and np.all(np.isinf(np.asarray(part.scenarios.first_start_s)))  # never attacked
        tested = family.events.sample(20)
        fields = ("load_step", "load_start_s", "gfl_step", "gfl_start_s")
        assert not all(np.array_equal(getattr(part.events, f), getattr(tested, f)) for f in fields), family.name


@pytest.mark.slow  # the suite's 15 families, rolled out for two controllers
def test_the_suite_draws_judge_every_family_and_the_benign_events(case):
    env, params = make(case)
    controllers = {
        "none": (env, params, no_control(env)),
        "integral": (env, params, integral_controller(env, params, gain=0.8)),
    }
    table = validation_table(case, controllers, cases=2, draws="suite")
    benign = [f.name for f in load_benign_families(case)]
    for name in benign:  # always armed, the integral controller answers every benign event; no control none
        assert table[name]["none"]["unnecessary_action_rate"] == 0.0
        assert table[name]["integral"]["unnecessary_action_rate"] == 1.0
    attacked = [name for name in table if name not in benign]
    assert all(0.0 <= table[n]["integral"]["recovery_rate"] <= 1.0 for n in attacked)
    assert table["persistent_5_10"]["none"]["recovery_rate"] == 0.0  # 5-10 % offsets leave the band uncorrected
    expected = np.mean([table[n]["none"]["recovery_rate"] for n in attacked] + [1.0] * len(benign))
    assert validation_scores(table)["none"] == pytest.approx(expected)


def test_confirmation_draws_are_the_suite_families_from_seeds_nothing_else_uses(case):
    env, _ = make(case)
    training = load_training_distribution(case, env.config)
    benign = load_benign_families(case)
    families, events = confirmation_families(case, env, env.config.test_families, tuple(benign))
    seeds = suite_seeds(case, env, CONFIRMATION_SEED_OFFSET)
    used = {f.attacks.seed for f in env.config.test_families} | {f.events.seed for f in benign}
    used |= {f.attacks.seed for f in training.families} | set(validation_seeds(case, env, training).values())
    used |= set(suite_seeds(case, env).values())
    assert not set(seeds.values()) & used
    assert len(set(seeds.values())) == len(seeds)
    for redrawn, family in zip(families, env.config.test_families, strict=True):
        assert redrawn.attacks.seed == seeds[family.name] != family.attacks.seed
        # Everything but the seed is the family's: its ranges, faults and criterion; its cases differ.
        assert dataclasses.replace(redrawn.attacks, seed=family.attacks.seed) == family.attacks
        assert (redrawn.name, redrawn.faults, redrawn.criterion) == (family.name, family.faults, family.criterion)
        drawn, tested = np.asarray(redrawn.attacks.sample(20).start_s), np.asarray(family.attacks.sample(20).start_s)
        assert not (drawn[:, None, :] == tested[None, :, :]).all(axis=-1).any(), family.name
    for redrawn, family in zip(events, benign, strict=True):
        assert redrawn.events.seed == seeds[family.name]
        assert dataclasses.replace(redrawn.events, seed=family.events.seed) == family.events


def test_a_confirmation_seed_on_a_suite_validation_seed_is_refused(edited_case, case):
    env, _ = make(case)
    family = env.config.test_families[1]
    # Another family's validation seed would be this family's confirmation seed.
    moved = family.attacks.seed + CONFIRMATION_SEED_OFFSET - VALIDATION_SEED_OFFSET
    copied = edited_case(f"seed = {env.config.test_families[2].attacks.seed}\n", f"seed = {moved}\n", 1)
    env, _ = make(copied)
    suite_seeds(copied, env)  # the validation draws alone are fine
    with pytest.raises(DataError, match=r"test_families\.\w+\.seed.*confirmation seed"):
        suite_seeds(copied, env, CONFIRMATION_SEED_OFFSET)
