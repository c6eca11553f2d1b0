"""False-data attacks on the grid-forming set-points: the training pool and the held-out test distribution.

An attack adds false offsets to the GFMs' set-points (paper eqs. 4-5). One scenario may attack one, two or all
GFMs at once (a coordinated attack), each with its own offsets, timing and shape: every field of an
:class:`AttackScenario` is per GFM, shape ``(..., n_gfm)``, and a GFM that is not attacked has ``attacked``
false and zeros everywhere else. On an attacked GFM the Vset offset ``dv`` (and the Pset offset ``dp``) is on
from ``start_s`` for ``duration_s``, shaped by

- a *ramp* (``ramp_s > 0``): the offset rises linearly from 0 to its full value over ``ramp_s`` seconds after
  ``start_s`` (a rate-limited, stealthy attack that stays inside the band for a while); ``ramp_s = 0`` is a step;
- an *intermittent* on/off square wave (``period_s > 0``): on for the first half of each period from
  ``start_s``, off for the second half; ``period_s = 0`` is constant.

Both the pool and the test distribution live in the case's ``environment.toml``; the test cases are drawn from
their own seed, never from a training seed.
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

# The fields of a scenario, in the order in which they are written (co-simulation specs, reports).
ATTACK_FIELDS = ("attacked", "dv", "dp", "start_s", "duration_s", "ramp_s", "period_s")
# The number of GFMs a scenario built by :func:`scenarios` is for when none is given: the default case's three.
DEFAULT_N_GFM = 3
SHAPES = ("step", "ramp", "oscillating")


class AttackScenario(struct.PyTreeNode):
    """One attack, or a table of them: every field has shape ``(..., n_gfm)`` (one entry per GFM)."""

    attacked: jax.Array  # bool: which GFMs the attack falsifies
    dv: jax.Array  # Vset offset, pu (0 where not attacked)
    dp: jax.Array  # Pset offset, pu of rating
    start_s: jax.Array
    duration_s: jax.Array
    ramp_s: jax.Array  # rise time of the offset, s (0: a step)
    period_s: jax.Array  # period of the on/off square wave, s (0: constant)

    @property
    def end_s(self) -> jax.Array:
        return self.start_s + self.duration_s

    @property
    def first_start_s(self) -> jax.Array:
        """The first attack instant over the attacked GFMs, shape ``(...)`` (inf if no GFM is attacked)."""
        return jnp.min(jnp.where(self.attacked, self.start_s, jnp.inf), axis=-1)

    @property
    def n_gfm(self) -> int:
        return int(np.shape(self.dv)[-1])

    def __len__(self) -> int:
        return int(np.shape(self.dv)[0])

    def take(self, index: int | np.ndarray | jax.Array) -> AttackScenario:
        return jax.tree_util.tree_map(lambda leaf: leaf[index], self)


@dataclass(frozen=True)
class TestDistribution:
    """Uniform ranges of the held-out test attacks.

    Each case attacks ``attacked_gfms`` distinct GFMs of ``gfm_indices``; every attacked GFM draws its own sign
    (shared by its Vset and Pset offsets), magnitudes, instant, duration and, by ``shape``, ramp time or period.
    """

    seed: int
    gfm_indices: tuple[int, ...]  # positions among the GFMs
    dv_magnitude: tuple[float, float]
    dp_magnitude: tuple[float, float]
    start_s: tuple[float, float]
    duration_s: tuple[float, float]
    n_gfm: int = DEFAULT_N_GFM  # the case's GFMs (the width of a scenario)
    shape: str = "step"  # "step", "ramp" (ramp_s drawn) or "oscillating" (period_s drawn)
    ramp_s: tuple[float, float] = (0.0, 0.0)
    period_s: tuple[float, float] = (0.0, 0.0)
    attacked_gfms: int = 1

    def sample(self, n: int, seed: int | None = None) -> AttackScenario:
        """``n`` test cases, drawn from the distribution's own seed unless another is given.

        A one-GFM step distribution draws sign, GFM, dv, dp, start and duration from one generator, in that
        order, and the ramp times or periods come after them, so a shape leaves the step cases' draws as they
        are.
        """
        rng = np.random.default_rng(self.seed if seed is None else seed)
        k = self.attacked_gfms
        size = n if k == 1 else (n, k)
        sign = rng.choice([-1.0, 1.0], size)
        if k == 1:
            gfm = rng.choice(np.array(self.gfm_indices), n)[:, None]
        else:
            gfm = rng.permuted(np.tile(np.array(self.gfm_indices), (n, 1)), axis=1)[:, :k]
        drawn = {
            "dv": sign * rng.uniform(*self.dv_magnitude, size),
            "dp": sign * rng.uniform(*self.dp_magnitude, size),
            "start_s": rng.uniform(*self.start_s, size),
            "duration_s": rng.uniform(*self.duration_s, size),
            "ramp_s": rng.uniform(*self.ramp_s, size) if self.shape == "ramp" else np.zeros(size),
            "period_s": rng.uniform(*self.period_s, size) if self.shape == "oscillating" else np.zeros(size),
        }
        rows = np.arange(n)[:, None]
        attacked = np.zeros((n, self.n_gfm), bool)
        attacked[rows, gfm] = True
        fields = {}
        for key, value in drawn.items():
            full = np.zeros((n, self.n_gfm))
            full[rows, gfm] = np.reshape(value, (n, k))
            fields[key] = full
        return per_gfm(attacked=attacked, **fields)


def per_gfm(*, attacked, dv, dp, start_s, duration_s, ramp_s=0.0, period_s=0.0) -> AttackScenario:
    """A scenario (or a table) from per-GFM array-likes of shape ``(..., n_gfm)`` (scalars broadcast to
    ``attacked``'s shape), float32; every field is zeroed where ``attacked`` is false."""
    attacked = np.asarray(attacked, bool)
    f32 = jnp.float32

    def field(value):
        return jnp.asarray(np.where(attacked, np.broadcast_to(np.asarray(value, np.float64), attacked.shape), 0.0), f32)

    return AttackScenario(
        attacked=jnp.asarray(attacked),
        dv=field(dv),
        dp=field(dp),
        start_s=field(start_s),
        duration_s=field(duration_s),
        ramp_s=field(ramp_s),
        period_s=field(period_s),
    )


def scenarios(
    *, gfm_index, dv, dp, start_s, duration_s, ramp_s=0.0, period_s=0.0, n_gfm: int = DEFAULT_N_GFM
) -> AttackScenario:
    """A table of one-GFM attacks from 1-D array-likes (``gfm_index``: the attacked GFM's position among the
    ``n_gfm`` GFMs), float32. :func:`per_gfm` builds coordinated attacks."""
    gfm_index = np.asarray(gfm_index, np.int64)
    if gfm_index.ndim != 1 or np.any((gfm_index < 0) | (gfm_index >= n_gfm)):
        raise ValueError(f"gfm_index {gfm_index.tolist()} must be a list of positions among {n_gfm} GFMs")
    attacked = np.arange(n_gfm)[None, :] == gfm_index[:, None]

    def column(value):
        return np.broadcast_to(np.asarray(value, np.float64), gfm_index.shape)[:, None]

    return per_gfm(
        attacked=attacked,
        dv=column(dv),
        dp=column(dp),
        start_s=column(start_s),
        duration_s=column(duration_s),
        ramp_s=column(ramp_s),
        period_s=column(period_s),
    )


def scenario_row(scenario: AttackScenario) -> dict[str, list]:
    """One scenario as plain per-GFM lists (``ATTACK_FIELDS``), for JSON and co-simulation specs."""
    return {key: np.asarray(getattr(scenario, key)).tolist() for key in ATTACK_FIELDS}


def scenario_from_row(row: dict[str, Any]) -> AttackScenario:
    """:func:`scenario_row`'s inverse (float32, as the environment holds it)."""
    return per_gfm(**{key: row[key] for key in ATTACK_FIELDS})


class Scenario(Protocol):
    """What the set-point rule reads of an attack: an :class:`AttackScenario` or a co-simulation case spec
    (every field per GFM)."""

    attacked: Any
    dv: Any
    dp: Any
    start_s: Any
    duration_s: Any
    ramp_s: Any
    period_s: Any


# Times less than this share of an integration step before a grid point count as on it: ``k * dt`` in float32
# can land a few ulps short of the point, and a finer grid (GridLAB-D's 1 ms in a 20 ms step) never gets close.
_GRID_SLACK = 1e-2


def _check_width(scenario: Scenario, n_gfm: int) -> None:
    """The ``attacked`` mask sets a scenario's width; its other fields broadcast against it (a scalar ``dv``
    is then the offset of every attacked GFM)."""
    width = np.shape(scenario.attacked)[-1] if np.ndim(scenario.attacked) else None
    if width != n_gfm:
        raise ValueError(f"the attack scenario is for {width} GFMs, the grid has {n_gfm}")


def set_point_offsets(scenario: Scenario, time_s: jax.Array, dt: float, n_gfm: int) -> tuple[jax.Array, jax.Array]:
    """The attack's (Vset, Pset) offsets on every GFM at times ``time_s``: two (n_times, n_gfm) arrays, pu.

    This is the attack rule of every engine. An offset is held over each integration step of ``dt``, and a
    GFM's attack is on in the steps whose start lies in ``[start_s, end_s)`` shifted back by half a step: it
    switches on (and off) at the integration step nearest its instant. Inside that window the offset is scaled
    by the attack's shape, read at the step's start ``t``: a ramp by ``clip((t - start_s) / ramp_s, 0, 1)``
    (computed as a product with ``1 / ramp_s``),
    a square wave by 1 in the first half of each period and 0 in the second (its edges by the same half-step
    rule). ``time_s`` may be finer than ``dt`` (GridLAB-D's 1 ms steps then see the set-points of the JAX step
    they fall in). ``jit``/``vmap``-able over the scenario, differentiable in ``dv``, ``dp`` and ``ramp_s``.
    """
    _check_width(scenario, n_gfm)
    time_s = jnp.asarray(time_s)
    step_start = jnp.floor(time_s / dt + _GRID_SLACK) * dt
    t = step_start[:, None]
    start_s, ramp_s, period_s = scenario.start_s, scenario.ramp_s, scenario.period_s
    end_s = start_s + scenario.duration_s
    active = scenario.attacked & (t >= start_s - 0.5 * dt) & (t < end_s - 0.5 * dt)
    # Per-GFM reciprocals, then products: XLA turns a division by a broadcast operand into that product
    # anyway, and the NumPy twin must compute the same.
    ramping = ramp_s > 0.0
    rise = jnp.clip((t - start_s) * (1.0 / jnp.where(ramping, ramp_s, 1.0)), 0.0, 1.0)
    level = jnp.where(ramping, rise, 1.0)
    pulsing = period_s > 0.0
    phase = (t - (start_s - 0.5 * dt)) * (1.0 / jnp.where(pulsing, period_s, 1.0))
    level = jnp.where(pulsing & (phase - jnp.floor(phase) >= 0.5), 0.0, level)
    return jnp.where(active, scenario.dv * level, 0.0), jnp.where(active, scenario.dp * level, 0.0)


def set_point_offsets_numpy(
    scenario: Scenario, time_s: np.ndarray, dt: float, n_gfm: int
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`set_point_offsets` in NumPy, operation for operation, for processes that run no JAX (the
    GridLAB-D federate); computed in the precision of ``time_s`` and the scenario's fields."""
    _check_width(scenario, n_gfm)
    time_s = np.asarray(time_s)
    step_start = np.floor(time_s / time_s.dtype.type(dt) + time_s.dtype.type(_GRID_SLACK)) * time_s.dtype.type(dt)
    t = step_start[:, None]
    start_s, duration_s = np.asarray(scenario.start_s), np.asarray(scenario.duration_s)
    ramp_s, period_s = np.asarray(scenario.ramp_s), np.asarray(scenario.period_s)
    dv, dp = np.asarray(scenario.dv), np.asarray(scenario.dp)
    half = step_start.dtype.type(0.5 * dt)
    end_s = start_s + duration_s
    active = np.asarray(scenario.attacked, bool) & (t >= start_s - half) & (t < end_s - half)
    zero, one = np.zeros((), ramp_s.dtype), np.ones((), ramp_s.dtype)
    ramping = ramp_s > zero
    rise = np.clip((t - start_s) * (one / np.where(ramping, ramp_s, one)), zero, one)
    level = np.where(ramping, rise, one)
    pulsing = period_s > zero
    phase = (t - (start_s - half)) * (one / np.where(pulsing, period_s, one))
    level = np.where(pulsing & (phase - np.floor(phase) >= ramp_s.dtype.type(0.5)), zero, level)
    out = np.zeros((), dv.dtype)
    return np.where(active, dv * level, out), np.where(active, dp * level, out)


class AttackSequences(struct.PyTreeNode):
    """False data as free sequences on the control grid, added to what a scenario's rule gives: the searched
    attacks of :mod:`jaxmg.env.adversary`, which no parametric shape can express. Entry ``k`` acts during control
    interval ``k`` (a set-point offset, held over its integration steps) or on the reading taken at its end (a
    sensor offset, on an owner's observed V / V_ss of its real buses). ``EnvParams.attack_sequences`` carries
    them; None (the default) adds nothing and every number stays as it was."""

    v_set: jax.Array  # (episode_steps, n_gfm) pu, added to each GFM's Vset
    p_set: jax.Array  # (episode_steps, n_gfm) pu of rating, added to each GFM's Pset
    sensor: jax.Array  # (episode_steps, n_agents, max_inverters_per_agent, 3) pu, added to the observed V / V_ss

    @classmethod
    def zeros(
        cls, steps: int, n_gfm: int, n_agents: int, max_inverters_per_agent: int, dtype: jnp.dtype = jnp.float32
    ) -> AttackSequences:
        return cls(
            v_set=jnp.zeros((steps, n_gfm), dtype),
            p_set=jnp.zeros((steps, n_gfm), dtype),
            sensor=jnp.zeros((steps, n_agents, max_inverters_per_agent, 3), dtype),
        )


def attack_started(scenario: Scenario, time_s: jax.Array, dt: float) -> jax.Array:
    """Whether any attacked GFM's attack has been on before ``time_s`` (the end of a control interval; any
    shape), by the same half-step rule: the reward counts an interval as attacked once the first integration
    step of the first attack lies inside it."""
    time_s = jnp.asarray(time_s)[..., None]
    return jnp.any(jnp.asarray(scenario.attacked) & (time_s > jnp.asarray(scenario.start_s) + 0.5 * dt), axis=-1)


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
    """``[[attack_pool]]`` rows: one-GFM attacks (``gfm``, ``dv``, ``dp``, ``start_s``, ``duration_s``, and
    optionally ``ramp_s`` and ``period_s``, 0 when left out)."""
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
                _number({"ramp_s": 0.0, **entry}, "ramp_s", path, where, minimum=0.0),
                _number({"period_s": 0.0, **entry}, "period_s", path, where, minimum=0.0),
            )
        )
    gfm_index, dv, dp, start, duration, ramp, period = zip(*rows, strict=True)
    return scenarios(
        gfm_index=gfm_index,
        dv=dv,
        dp=dp,
        start_s=start,
        duration_s=duration,
        ramp_s=ramp,
        period_s=period,
        n_gfm=len(gfm_numbers),
    )


# The keys of a shape that draws a range of its own, and the shape that needs it.
_SHAPE_RANGES = {"ramp_s": "ramp", "period_s": "oscillating"}


def parse_test_distribution(
    data: dict[str, Any], gfm_numbers: tuple[int, ...], path: Path, *, section: str = "test_attacks"
) -> TestDistribution:
    """The ranges of ``data[section]``: ``seed``, ``gfms``, the four ``[low, high]`` ranges and optionally
    ``shape`` (``"step"``, the default, ``"ramp"`` with a ``ramp_s`` range, or ``"oscillating"`` with a
    ``period_s`` range, both above 0) and ``attacked_gfms`` (how many distinct GFMs of ``gfms`` each case
    attacks at once, default 1)."""
    table = data.get(section)
    if not isinstance(table, dict):
        raise DataError(path, None, section, None, "missing section")
    seed = table.get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise DataError(path, None, f"{section}.seed", seed, "must be a non-negative integer")
    numbers = table.get("gfms")
    if not isinstance(numbers, list) or not numbers:
        raise DataError(path, None, f"{section}.gfms", numbers, "must be a non-empty list of GFM numbers")
    gfm_indices = tuple(_gfm_position(n, gfm_numbers, path, f"{section}.gfms") for n in numbers)
    shape = table.get("shape", "step")
    if shape not in SHAPES:
        raise DataError(path, None, f"{section}.shape", shape, f"must be one of {list(SHAPES)}")
    shape_ranges = {}
    for key, needs in _SHAPE_RANGES.items():
        if shape == needs:
            low, high = _range(table, key, path, section=section)
            if low <= 0.0:
                raise DataError(path, None, f"{section}.{key}", table[key], f"a {needs} attack needs it above 0")
            shape_ranges[key] = (low, high)
        elif key in table:
            raise DataError(path, None, f"{section}.{key}", table[key], f'only a shape = "{needs}" attack takes it')
    attacked_gfms = table.get("attacked_gfms", 1)
    distinct = len(set(gfm_indices))
    if isinstance(attacked_gfms, bool) or not isinstance(attacked_gfms, int) or not 1 <= attacked_gfms <= distinct:
        raise DataError(
            path, None, f"{section}.attacked_gfms", attacked_gfms, f"must be an integer from 1 to {distinct}"
        )
    return TestDistribution(
        seed=seed,
        gfm_indices=gfm_indices,
        **{
            key: _range(table, key, path, section=section)
            for key in ("dv_magnitude", "dp_magnitude", "start_s", "duration_s")
        },
        n_gfm=len(gfm_numbers),
        shape=shape,
        attacked_gfms=attacked_gfms,
        **shape_ranges,
    )


# How a family judges recovery: the voltage band alone, or the voltage band and the frequency band.
CRITERIA = ("voltage", "voltage_and_frequency")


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
    criterion: str = "voltage"  # one of CRITERIA: what recovery must bring back inside its band


def parse_test_families(data: dict[str, Any], gfm_numbers: tuple[int, ...], path: Path) -> tuple[TestFamily, ...]:
    """``[test_families.<name>]`` tables: each takes the keys of ``[test_attacks]`` (a key left out keeps that
    table's value, except ``seed``, which every family must give, and no two may share), ``cases``, an
    optional ``faults`` table of numbers and an optional ``criterion`` (one of :data:`CRITERIA`, default
    ``"voltage"``)."""
    families = data.get("test_families", {})
    if not isinstance(families, dict):
        raise DataError(path, None, "test_families", None, "must be a table of [test_families.<name>] tables")
    base = data.get("test_attacks", {})
    parsed: list[TestFamily] = []
    seeds: dict[int, str] = {}  # a family's seed -> the section that took it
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
        criterion = table.get("criterion", "voltage")
        if criterion not in CRITERIA:
            raise DataError(path, None, f"{section}.criterion", criterion, f"must be one of {list(CRITERIA)}")
        own = ("cases", "faults", "criterion")
        merged = {**base, **{k: v for k, v in table.items() if k not in own}}
        attacks = parse_test_distribution({section: merged}, gfm_numbers, path, section=section)
        if attacks.seed in seeds:
            raise DataError(path, None, f"{section}.seed", attacks.seed, f"already the seed of {seeds[attacks.seed]}")
        seeds[attacks.seed] = section
        faults_items = tuple((k, float(v)) for k, v in sorted(faults.items()))
        parsed.append(TestFamily(name, attacks, cases, faults_items, criterion))
    return tuple(parsed)


__all__ = [
    "ATTACK_FIELDS",
    "CRITERIA",
    "DEFAULT_N_GFM",
    "SHAPES",
    "AttackScenario",
    "AttackSequences",
    "Scenario",
    "TestDistribution",
    "TestFamily",
    "attack_started",
    "parse_attack_pool",
    "parse_test_distribution",
    "parse_test_families",
    "per_gfm",
    "scenario_from_row",
    "scenario_row",
    "scenarios",
    "set_point_offsets",
    "set_point_offsets_numpy",
]
