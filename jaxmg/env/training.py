"""The training distribution of a case: attack families and fault ranges, drawn from training seeds only.

The paper trains on its seven-attack pool (``[[attack_pool]]``) in a fault-free grid, and its agents fail as
soon as a meter is noisy or a link is late (the evaluation suite's families show it). Robust training
randomises the episodes instead (domain randomisation), from the case's ``environment.toml``:

- ``[training_families.<name>]``: attack families in the schema of ``[test_families.<name>]`` (a key left out
  keeps ``[test_attacks]``'s value), each drawn from a seed of its own that no test family uses; the table
  of training attacks is the pool followed by every family's ``cases`` draws, and ``reset`` picks one
  uniformly, so ``cases`` weighs a family.
- ``[training_faults]``: per episode and per agent, with probability ``clean_fraction`` no fault at all,
  otherwise each listed fault drawn uniformly in its ``[low, high]`` (``correction_delay`` as an integer in
  it, both ends included). Faults left out stay off.
- ``[training_events]`` (used when the training config's ``benign_episodes`` is on): episodes without an
  attack and benign events (:mod:`jaxmg.env.events`), so that the agents meet episodes in which every
  correction is charged: ``no_attack_fraction`` of the episodes carry no attack at all (every step is "before
  the attack"), and ``event_fraction`` of the episodes, attacked or not, carry one event drawn from the ranges
  of a ``[benign_families.<name>]`` table (``seed``, ``cases`` draws, ``load_step`` ...), on a seed of its own.
  Without the table no episode is benign.

The evaluation suite's families never come from here: test families draw from their own seeds, and a
training seed equal to a test seed is refused.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from jaxmg.env.attacks import AttackScenario, TestFamily, parse_test_distribution
from jaxmg.env.config import CONFIG_FILE, EnvConfig
from jaxmg.env.environment import EnvParams
from jaxmg.env.events import (
    BenignDistribution,
    BenignEvent,
    never_attacked,
    parse_benign_distribution,
    parse_benign_families,
    positive_cases,
)
from jaxmg.env.faults import Faults
from jaxmg.env.link import MAX_CORRECTION_DELAY
from jaxmg.errors import DataError
from jaxmg.grid.case import Case

# The faults a training episode may carry, and the range each value must lie in.
RANDOMISED_FAULTS = {
    "noise_std": (0.0, 0.1),
    "bias": (-0.1, 0.1),
    "dropout_prob": (0.0, 1.0),
    "correction_delay": (0, MAX_CORRECTION_DELAY),
    "correction_drop_prob": (0.0, 1.0),
}


@dataclass(frozen=True)
class FaultRanges:
    """Per-episode fault ranges (static: a ``jit`` constant)."""

    clean_fraction: float
    ranges: tuple[tuple[str, tuple[float, float]], ...]  # (fault name, (low, high)), sorted by name

    def sample(self, key: jax.Array, n_agents: int, dtype: jnp.dtype = jnp.float32) -> Faults:
        """One episode's faults, independent per agent; ``vmap`` over keys for a batch."""
        clean_key, key = jax.random.split(key)
        faulty = jax.random.uniform(clean_key, (n_agents,)) >= self.clean_fraction
        drawn = {}
        for k, (name, (low, high)) in enumerate(self.ranges):
            field_key = jax.random.fold_in(key, k)
            if name == "correction_delay":
                value = jax.random.randint(field_key, (n_agents,), int(low), int(high) + 1)
                drawn[name] = jnp.where(faulty, value, 0).astype(jnp.int32)
            else:
                value = jax.random.uniform(field_key, (n_agents,), dtype, low, high)
                drawn[name] = jnp.where(faulty, value, jnp.zeros((), dtype))
        return Faults.none(n_agents, dtype).with_values(n_agents, dtype, **drawn)


@dataclass(frozen=True)
class TrainingEvents:
    """``[training_events]``: how many training episodes are unattacked, how many carry a benign event, and the
    events' ranges (static: a ``jit`` constant)."""

    no_attack_fraction: float
    event_fraction: float
    events: BenignDistribution
    cases: int  # events drawn from ``events``' seed

    def events_table(self, dtype: jnp.dtype) -> BenignEvent:
        """The table ``reset`` draws an episode's event from uniformly: ``cases`` events, then as many rows of
        "no event" as make ``event_fraction`` of the rows events."""
        none = round(self.cases * (1.0 - self.event_fraction) / self.event_fraction)
        drawn = self.events.sample(self.cases)
        return _concatenate([drawn, BenignEvent.none(none, dtype)]) if none else drawn

    def unattacked_rows(self, attacked_rows: int) -> int:
        """Rows of "no attack" that make ``no_attack_fraction`` of a table of ``attacked_rows`` attacks."""
        return round(attacked_rows * self.no_attack_fraction / (1.0 - self.no_attack_fraction))


def _concatenate(tables: list) -> Any:
    return jax.tree_util.tree_map(lambda *leaves: jnp.concatenate(leaves).astype(leaves[0].dtype), *tables)


@dataclass(frozen=True)
class TrainingDistribution:
    families: tuple[TestFamily, ...]
    faults: FaultRanges
    events: TrainingEvents | None = None

    def scenarios(self, pool: AttackScenario) -> AttackScenario:
        """The table of training attacks: the pool, then every family's draws from its own seed, then the
        unattacked episodes' rows."""
        table = _concatenate([pool] + [family.attacks.sample(family.cases) for family in self.families])
        if self.events is None or self.events.no_attack_fraction == 0.0:
            return table
        dtype = table.dv.dtype
        return _concatenate([table, never_attacked(self.events.unattacked_rows(len(table)), table.dv.shape[-1], dtype)])

    def params(self, params: EnvParams) -> EnvParams:
        """``params`` with the training attacks in place of the pool alone, and the training events."""
        params = params.replace(scenarios=self.scenarios(params.scenarios))
        if self.events is None:
            return params
        return params.replace(events=self.events.events_table(params.v_steady.dtype))


def _fault_ranges(data: dict[str, Any], path) -> FaultRanges:
    table = data.get("training_faults", {})
    if not isinstance(table, dict):
        raise DataError(path, None, "training_faults", table, "must be a table")
    clean = table.get("clean_fraction", 1.0)
    if isinstance(clean, bool) or not isinstance(clean, int | float) or not 0.0 <= clean <= 1.0:
        raise DataError(path, None, "training_faults.clean_fraction", clean, "must be a number in [0, 1]")
    ranges = []
    for name, value in sorted(table.items()):
        if name == "clean_fraction":
            continue
        where = f"training_faults.{name}"
        if name not in RANDOMISED_FAULTS:
            raise DataError(path, None, where, value, f"not one of {sorted(RANDOMISED_FAULTS)}")
        lowest, highest = RANDOMISED_FAULTS[name]
        ok = (
            isinstance(value, list)
            and len(value) == 2
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        )
        if not ok or not lowest <= value[0] <= value[1] <= highest:
            raise DataError(path, None, where, value, f"must be a [low, high] pair within [{lowest}, {highest}]")
        if name == "correction_delay" and not all(float(v).is_integer() for v in value):
            raise DataError(path, None, where, value, "delays are whole control steps")
        ranges.append((name, (float(value[0]), float(value[1]))))
    return FaultRanges(clean_fraction=float(clean), ranges=tuple(ranges))


def _fraction(table: dict[str, Any], key: str, path, *, below_one: bool) -> float:
    value = table.get(key)
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not 0.0 <= value <= 1.0
        or (below_one and value == 1.0)
    ):
        bound = "[0, 1)" if below_one else "[0, 1]"
        raise DataError(path, None, f"training_events.{key}", value, f"must be a number in {bound}")
    return float(value)


def _training_events(
    data: dict[str, Any], gfl_numbers: tuple[int, ...], path, test_seeds: dict
) -> TrainingEvents | None:
    table = data.get("training_events")
    if table is None:
        return None
    fractions = frozenset({"cases", "no_attack_fraction", "event_fraction"})
    events = parse_benign_distribution(table, gfl_numbers, path, "training_events", fractions)
    if events.seed in test_seeds:
        raise DataError(path, None, "training_events.seed", events.seed, f"is the seed of {test_seeds[events.seed]}")
    event_fraction = _fraction(table, "event_fraction", path, below_one=False)
    if event_fraction == 0.0:
        raise DataError(path, None, "training_events.event_fraction", 0.0, "must be above 0 (or leave the table out)")
    return TrainingEvents(
        no_attack_fraction=_fraction(table, "no_attack_fraction", path, below_one=True),
        event_fraction=event_fraction,
        events=events,
        cases=positive_cases(table, path, "training_events"),
    )


def load_training_distribution(case: Case, config: EnvConfig) -> TrainingDistribution:
    """The case's ``[training_families.*]``, ``[training_faults]`` and ``[training_events]`` (module docstring)."""
    path = case.folder / CONFIG_FILE
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as error:
        raise DataError(path, None, "(toml)", None, str(error)) from None
    gfm_numbers = tuple(g.number for g in case.gfms)
    tables = data.get("training_families", {})
    if not isinstance(tables, dict):
        raise DataError(path, None, "training_families", None, "must be a table of [training_families.<name>]")
    test_seeds = {f.attacks.seed: f.name for f in config.test_families} | {config.test_attacks.seed: "test_attacks"}
    gfl_numbers = tuple(g.number for g in case.gfls)
    test_seeds |= {f.events.seed: f.name for f in parse_benign_families(data, gfl_numbers, path)}
    families: list[TestFamily] = []
    seeds: dict[int, str] = {}
    for name, table in tables.items():
        section = f"training_families.{name}"
        if not isinstance(table, dict) or "seed" not in table:
            raise DataError(path, None, f"{section}.seed", None, "missing: every family draws from its own seed")
        cases = table.get("cases")
        if isinstance(cases, bool) or not isinstance(cases, int) or cases < 1:
            raise DataError(path, None, f"{section}.cases", cases, "must be a positive integer")
        merged = {**data.get("test_attacks", {}), **{k: v for k, v in table.items() if k != "cases"}}
        attacks = parse_test_distribution({section: merged}, gfm_numbers, path, section=section)
        if attacks.seed in test_seeds:
            raise DataError(path, None, f"{section}.seed", attacks.seed, f"is the seed of {test_seeds[attacks.seed]}")
        if attacks.seed in seeds:
            raise DataError(path, None, f"{section}.seed", attacks.seed, f"already the seed of {seeds[attacks.seed]}")
        seeds[attacks.seed] = section
        families.append(TestFamily(name, attacks, cases, ()))
    events = _training_events(data, gfl_numbers, path, test_seeds)
    if events is not None and events.events.seed in seeds:
        raise DataError(
            path, None, "training_events.seed", events.events.seed, f"already the seed of {seeds[events.events.seed]}"
        )
    return TrainingDistribution(tuple(families), _fault_ranges(data, path), events)


__all__ = [
    "RANDOMISED_FAULTS",
    "FaultRanges",
    "TrainingDistribution",
    "TrainingEvents",
    "load_training_distribution",
]
