"""False-data attacks on the grid-forming set-points: the training pool and the held-out test distribution.

An attack adds a false offset ``dv`` to one GFM's Vset (and ``dp`` to its Pset) from ``start_s`` for
``duration_s`` (paper eqs. 4-5). Both the pool and the test distribution live in the case's
``environment.toml``; the test cases are drawn from their own seed, never from a training seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxmg.errors import DataError


@struct.dataclass
class AttackScenario:
    """One attack, or a table of them (every field with the same leading axis)."""

    gfm_index: jax.Array  # int32: which GFM, as its position among the case's GFMs (0 for inverter 1)
    dv: jax.Array  # Vset offset, pu
    dp: jax.Array  # Pset offset, pu of rating
    start_s: jax.Array
    duration_s: jax.Array

    @property
    def end_s(self) -> jax.Array:
        return self.start_s + self.duration_s

    def __len__(self) -> int:
        return int(np.shape(self.gfm_index)[0])

    def take(self, index: jax.Array) -> AttackScenario:
        return jax.tree_util.tree_map(lambda leaf: leaf[index], self)


@dataclass(frozen=True)
class TestDistribution:
    """Uniform ranges of the held-out test attacks."""

    seed: int
    gfm_indices: tuple[int, ...]  # positions among the GFMs
    dv_magnitude: tuple[float, float]
    dp_magnitude: tuple[float, float]
    start_s: tuple[float, float]
    duration_s: tuple[float, float]

    def sample(self, n: int, seed: int | None = None) -> AttackScenario:
        """``n`` test cases, drawn from the distribution's own seed unless another is given."""
        rng = np.random.default_rng(self.seed if seed is None else seed)
        sign = rng.choice([-1.0, 1.0], n)
        return scenarios(
            gfm_index=rng.choice(np.array(self.gfm_indices), n),
            dv=sign * rng.uniform(*self.dv_magnitude, n),
            dp=sign * rng.uniform(*self.dp_magnitude, n),
            start_s=rng.uniform(*self.start_s, n),
            duration_s=rng.uniform(*self.duration_s, n),
        )


def scenarios(*, gfm_index, dv, dp, start_s, duration_s) -> AttackScenario:
    """A table of attacks from array-likes (GFM positions as integers), float32."""
    f32 = jnp.float32
    return AttackScenario(
        gfm_index=jnp.asarray(np.asarray(gfm_index), jnp.int32),
        dv=jnp.asarray(np.asarray(dv), f32),
        dp=jnp.asarray(np.asarray(dp), f32),
        start_s=jnp.asarray(np.asarray(start_s), f32),
        duration_s=jnp.asarray(np.asarray(duration_s), f32),
    )


class Scenario(Protocol):
    """What the set-point rule reads of an attack: an :class:`AttackScenario` or a co-simulation case spec."""

    gfm_index: Any
    dv: Any
    dp: Any
    start_s: Any
    duration_s: Any


# Times less than this share of an integration step before a grid point count as on it: ``k * dt`` in float32
# can land a few ulps short of the point, and a finer grid (GridLAB-D's 1 ms in a 20 ms step) never gets close.
_GRID_SLACK = 1e-2


def set_point_offsets(scenario: Scenario, time_s: jax.Array, dt: float, n_gfm: int) -> tuple[jax.Array, jax.Array]:
    """The attack's (Vset, Pset) offsets on every GFM at times ``time_s``: two (n_times, n_gfm) arrays, pu.

    This is the attack rule of every engine. An offset is held over each integration step of ``dt``, and the
    attack is on in the steps whose start lies in ``[start_s, end_s)`` shifted back by half a step: it switches
    on (and off) at the integration step nearest its instant. ``time_s`` may be finer than ``dt`` (GridLAB-D's
    1 ms steps then see the set-points of the JAX step they fall in). ``jit``/``vmap``-able over the scenario.
    """
    time_s = jnp.asarray(time_s)
    step_start = jnp.floor(time_s / dt + _GRID_SLACK) * dt
    end_s = scenario.start_s + scenario.duration_s
    active = (step_start >= scenario.start_s - 0.5 * dt) & (step_start < end_s - 0.5 * dt)
    target = (jnp.arange(n_gfm) == scenario.gfm_index)[None, :] & active[:, None]
    return jnp.where(target, scenario.dv, 0.0), jnp.where(target, scenario.dp, 0.0)


def set_point_offsets_numpy(
    scenario: Scenario, time_s: np.ndarray, dt: float, n_gfm: int
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`set_point_offsets` in NumPy, operation for operation, for processes that run no JAX (the
    GridLAB-D federate); computed in the precision of ``time_s`` and the scenario's fields."""
    time_s = np.asarray(time_s)
    step_start = np.floor(time_s / time_s.dtype.type(dt) + time_s.dtype.type(_GRID_SLACK)) * time_s.dtype.type(dt)
    start_s, duration_s = np.asarray(scenario.start_s), np.asarray(scenario.duration_s)
    half = step_start.dtype.type(0.5 * dt)
    end_s = start_s + duration_s
    active = (step_start >= start_s - half) & (step_start < end_s - half)
    target = (np.arange(n_gfm) == scenario.gfm_index)[None, :] & active[:, None]
    zero = np.zeros((), np.asarray(scenario.dv).dtype)
    return np.where(target, np.asarray(scenario.dv), zero), np.where(target, np.asarray(scenario.dp), zero)


def attack_started(scenario: Scenario, time_s: jax.Array, dt: float) -> jax.Array:
    """Whether the attack has been on before ``time_s`` (the end of a control interval), by the same half-step
    rule: the reward counts an interval as attacked once the attack's first integration step lies inside it."""
    return jnp.asarray(time_s) > scenario.start_s + 0.5 * dt


def _number(entry: dict[str, Any], key: str, path: Path, where: str, *, minimum: float | None = None) -> float:
    if key not in entry:
        raise DataError(path, None, f"{where}.{key}", None, "missing")
    value = entry[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
        raise DataError(path, None, f"{where}.{key}", value, "must be a finite number")
    if minimum is not None and value < minimum:
        raise DataError(path, None, f"{where}.{key}", value, f"must be at least {minimum}")
    return float(value)


def _gfm_position(number: Any, gfm_numbers: tuple[int, ...], path: Path, where: str) -> int:
    if number not in gfm_numbers:
        raise DataError(path, None, where, number, f"not a grid-forming inverter; those are {list(gfm_numbers)}")
    return gfm_numbers.index(number)


def _range(
    table: dict[str, Any], key: str, path: Path, *, minimum: float = 0.0, section: str = "test_attacks"
) -> tuple[float, float]:
    where = f"{section}.{key}"
    value = table.get(key)
    if not isinstance(value, list) or len(value) != 2:
        raise DataError(path, None, where, value, "must be a [low, high] pair")
    low = _number({"low": value[0]}, "low", path, where, minimum=minimum)
    high = _number({"high": value[1]}, "high", path, where, minimum=minimum)
    if high < low:
        raise DataError(path, None, where, value, "high is below low")
    return low, high


def parse_attack_pool(data: dict[str, Any], gfm_numbers: tuple[int, ...], path: Path) -> AttackScenario:
    pool = data.get("attack_pool")
    if not isinstance(pool, list) or not pool:
        raise DataError(path, None, "attack_pool", None, "needs at least one [[attack_pool]] entry")
    rows = []
    for k, entry in enumerate(pool):
        where = f"attack_pool[{k}]"
        rows.append(
            (
                _gfm_position(entry.get("gfm"), gfm_numbers, path, f"{where}.gfm"),
                _number(entry, "dv", path, where),
                _number(entry, "dp", path, where),
                _number(entry, "start_s", path, where, minimum=0.0),
                _number(entry, "duration_s", path, where, minimum=0.0),
            )
        )
    gfm_index, dv, dp, start, duration = zip(*rows, strict=True)
    return scenarios(gfm_index=gfm_index, dv=dv, dp=dp, start_s=start, duration_s=duration)


def parse_test_distribution(
    data: dict[str, Any], gfm_numbers: tuple[int, ...], path: Path, *, section: str = "test_attacks"
) -> TestDistribution:
    """The ranges of ``data[section]`` (a table of ``seed``, ``gfms`` and the four ``[low, high]`` ranges)."""
    table = data.get(section)
    if not isinstance(table, dict):
        raise DataError(path, None, section, None, "missing section")
    seed = table.get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise DataError(path, None, f"{section}.seed", seed, "must be a non-negative integer")
    numbers = table.get("gfms")
    if not isinstance(numbers, list) or not numbers:
        raise DataError(path, None, f"{section}.gfms", numbers, "must be a non-empty list of GFM numbers")
    return TestDistribution(
        seed=seed,
        gfm_indices=tuple(_gfm_position(n, gfm_numbers, path, f"{section}.gfms") for n in numbers),
        **{
            key: _range(table, key, path, section=section)
            for key in ("dv_magnitude", "dp_magnitude", "start_s", "duration_s")
        },
    )


@dataclass(frozen=True)
class TestFamily:
    """One family of the evaluation suite: held-out attacks from its own seed, and the faults of its episodes.

    ``faults`` maps the environment's fault settings (see :mod:`jaxmg.env.environment`) to their values; the
    environment checks them, so that this module stays the attacks' alone.
    """

    name: str
    attacks: TestDistribution
    cases: int
    faults: tuple[tuple[str, float], ...]


def parse_test_families(data: dict[str, Any], gfm_numbers: tuple[int, ...], path: Path) -> tuple[TestFamily, ...]:
    """``[test_families.<name>]`` tables: each takes the keys of ``[test_attacks]`` (a key left out keeps that
    table's value, except ``seed``, which every family must give, and no two may share), ``cases`` and an
    optional ``faults`` table of numbers."""
    families = data.get("test_families", {})
    if not isinstance(families, dict):
        raise DataError(path, None, "test_families", None, "must be a table of [test_families.<name>] tables")
    base = data.get("test_attacks", {})
    parsed, seeds = [], {}
    for name, table in families.items():
        section = f"test_families.{name}"
        if not isinstance(table, dict):
            raise DataError(path, None, section, table, "must be a table")
        if "seed" not in table:
            raise DataError(path, None, f"{section}.seed", None, "missing: every family draws from its own seed")
        cases = table.get("cases")
        if isinstance(cases, bool) or not isinstance(cases, int) or cases < 1:
            raise DataError(path, None, f"{section}.cases", cases, "must be a positive integer")
        faults = table.get("faults", {})
        if not isinstance(faults, dict):
            raise DataError(path, None, f"{section}.faults", faults, "must be a table of numbers")
        for key in faults:
            _number(faults, key, path, f"{section}.faults")
        merged = {**base, **{k: v for k, v in table.items() if k not in ("cases", "faults")}}
        attacks = parse_test_distribution({section: merged}, gfm_numbers, path, section=section)
        if attacks.seed in seeds:
            raise DataError(path, None, f"{section}.seed", attacks.seed, f"already the seed of {seeds[attacks.seed]}")
        seeds[attacks.seed] = section
        parsed.append(TestFamily(name, attacks, cases, tuple((k, float(v)) for k, v in sorted(faults.items()))))
    return tuple(parsed)


__all__ = [
    "AttackScenario",
    "Scenario",
    "TestDistribution",
    "TestFamily",
    "attack_started",
    "parse_attack_pool",
    "parse_test_distribution",
    "parse_test_families",
    "scenarios",
    "set_point_offsets",
    "set_point_offsets_numpy",
]
