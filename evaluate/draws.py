"""Which seeds draw which cases: test draws, validation draws and confirmation draws, which never meet.

Every family of a case draws its cases from a seed of its own (``environment.toml``): the training families
from training seeds, the evaluation suite's test and benign families from test seeds. Choices are made on
validation draws: a training family's seed, or a suite family's test seed, plus
:data:`VALIDATION_SEED_OFFSET`. A choice made with the test draws in sight (a value read off a probe of the test
cases) is not checked by those draws; it is checked once on the confirmation draws: each suite family's test
seed plus :data:`CONFIRMATION_SEED_OFFSET`, which no training, tuning, validation or test draw uses.
"""

from __future__ import annotations

import dataclasses

from jaxmg.env.attacks import TestFamily
from jaxmg.env.environment import MicrogridEnv
from jaxmg.env.events import BenignFamily, load_benign_families
from jaxmg.env.training import TrainingDistribution, load_training_distribution
from jaxmg.errors import DataError
from jaxmg.grid.case import Case

# Far from the training seeds (1001...), from the test seeds (2026xxxx) and from each other, so that the draws
# never meet; the functions below check it for the case at hand.
VALIDATION_SEED_OFFSET = 500_000
CONFIRMATION_SEED_OFFSET = 700_000
BENIGN = "benign"  # the name of the training events' validation draws


def validation_seeds(case: Case, env: MicrogridEnv, training: TrainingDistribution) -> dict[str, int]:
    """``{family: validation seed}`` of the training families (and :data:`BENIGN` for the training events);
    raises DataError if one equals a test seed."""
    seeds = {family.name: family.attacks.seed + VALIDATION_SEED_OFFSET for family in training.families}
    if training.events is not None:
        seeds[BENIGN] = training.events.events.seed + VALIDATION_SEED_OFFSET
    test = {f.attacks.seed for f in env.config.test_families} | {env.config.test_attacks.seed}
    for name, seed in seeds.items():
        if seed in test:
            path = case.folder / "environment.toml"
            raise DataError(path, None, f"training_families.{name}.seed", seed - VALIDATION_SEED_OFFSET,
                            f"its validation seed {seed} is a test seed")  # fmt: skip
    return seeds


def suite_seeds(case: Case, env: MicrogridEnv, offset: int = VALIDATION_SEED_OFFSET) -> dict[str, int]:
    """``{family: seed}`` for the evaluation suite's test and benign families: each family's test seed plus
    ``offset`` (:data:`VALIDATION_SEED_OFFSET` or :data:`CONFIRMATION_SEED_OFFSET`); raises DataError if one
    is a seed the case already uses (a test, a training or a training validation seed, and for confirmation
    draws a suite validation seed) or another family's."""
    training = load_training_distribution(case, env.config)
    benign = load_benign_families(case)
    used = {f.attacks.seed for f in env.config.test_families} | {env.config.test_attacks.seed}
    used |= {f.events.seed for f in benign} | set(validation_seeds(case, env, training).values())
    used |= {f.attacks.seed for f in training.families}
    if training.events is not None:
        used.add(training.events.events.seed)
    if offset != VALIDATION_SEED_OFFSET:
        used |= set(suite_seeds(case, env).values())
    draws = "validation" if offset == VALIDATION_SEED_OFFSET else "confirmation"
    seeds: dict[str, int] = {}
    sections = [("test_families", f.name, f.attacks.seed) for f in env.config.test_families]
    sections += [("benign_families", f.name, f.events.seed) for f in benign]
    for section, name, seed in sections:
        drawn = seed + offset
        if drawn in used or drawn in seeds.values():
            raise DataError(case.folder / "environment.toml", None, f"{section}.{name}.seed", seed,
                            f"its {draws} seed {drawn} is a seed the case already uses")  # fmt: skip
        seeds[name] = drawn
    return seeds


def confirmation_families(
    case: Case, env: MicrogridEnv, families: tuple[TestFamily, ...], benign: tuple[BenignFamily, ...]
) -> tuple[tuple[TestFamily, ...], tuple[BenignFamily, ...]]:
    """``families`` and ``benign`` (suite families of the case) drawn from their confirmation seeds
    (:func:`suite_seeds` at :data:`CONFIRMATION_SEED_OFFSET`): the same attacks, faults, events and criteria,
    other cases."""
    seeds = suite_seeds(case, env, CONFIRMATION_SEED_OFFSET)
    redrawn = tuple(
        dataclasses.replace(f, attacks=dataclasses.replace(f.attacks, seed=seeds[f.name])) for f in families
    )
    events = tuple(dataclasses.replace(f, events=dataclasses.replace(f.events, seed=seeds[f.name])) for f in benign)
    return redrawn, events
