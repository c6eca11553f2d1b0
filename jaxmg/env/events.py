"""Benign operating events: load steps and GFL output steps, the ordinary changes that are not attacks.

The paper's reward charges every correction made before an attack (the invalid-action penalty, ``-c |V_res|``):
a controller should leave the set-points alone while nothing is wrong. Attacks alone cannot test that, since
before an attack the grid sits still at its steady state. A benign event moves the voltages without anyone
falsifying anything: the load level steps by a fraction of itself, or one grid-following inverter's output
steps (a cloud over its PV, a re-dispatch). The GFMs' droops absorb such a step by themselves; a controller
that corrects a GFM's Vset in reply makes an unnecessary action. ``evaluate.benchmark`` runs the case's
``[benign_families.<name>]`` (episodes with an event and no attack) and reports the unnecessary-action rate.

An event is one row of :class:`BenignEvent` (or a table of them on a leading axis): a load step ``load_step``
(a fraction: +0.1 raises every constant-power and constant-current load by 10 %) at ``load_start_s``, and a
step ``gfl_step`` of GFL ``gfl_index``'s P and Q set-points (a fraction of them) at ``gfl_start_s``. Both are
persistent. :func:`event_inputs` turns it into the per-integration-step ``load_scale`` and ``gfl_scale`` of
:class:`jaxmg.dynamics.model.SetPoints` with the attacks' own switching rule (an event switches at the
integration step nearest its instant), by calling :func:`jaxmg.env.attacks.set_point_offsets` itself, so the
two can never disagree on when something happens. "No event" (:meth:`BenignEvent.none`) is steps of 0 that
never start, and gives the scales exactly 1: every number of an episode without an event is unchanged.

GridLAB-D: the replay (``validate.gridlabd``) cannot express benign events yet. Its GLM holds the loads as
fixed ZIP ``load`` objects and its federate publishes only voltages and subscribes to the GFMs' set-points;
a load step would need either a GridLAB-D ``player`` object per load (``constant_power_A`` ... from a
schedule written by :func:`event_inputs_numpy` on the 1 ms grid) or HELICS publications of the loads'
``constant_power_X`` (and, for a GFL step, the GFLs' ``Pref``/``Qref``) from the federate at the switching
step. :func:`event_inputs_numpy` is the NumPy twin that such a federate would use, as it uses
:func:`jaxmg.env.attacks.set_point_offsets_numpy` for the attacks.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxmg.env.attacks import AttackScenario, scenarios, set_point_offsets, set_point_offsets_numpy
from jaxmg.env.config import CONFIG_FILE
from jaxmg.errors import DataError
from jaxmg.grid.case import Case


class BenignEvent(struct.PyTreeNode):
    """One benign event, or a table of them (every field with the same leading axis)."""

    load_step: jax.Array  # fraction of the (non-impedance) load added at load_start_s: 0.1 = +10 %
    load_start_s: jax.Array
    gfl_index: jax.Array  # int32: which GFL, as its position among the case's GFLs (0 for inverter 2)
    gfl_step: jax.Array  # fraction of that GFL's P and Q set-points added at gfl_start_s: -0.3 = -30 %
    gfl_start_s: jax.Array

    def __len__(self) -> int:
        return int(np.shape(self.gfl_index)[0])

    def take(self, index: jax.Array) -> BenignEvent:
        return jax.tree_util.tree_map(lambda leaf: leaf[index], self)

    @classmethod
    def none(cls, rows: int | None = None, dtype: jnp.dtype = jnp.float32) -> BenignEvent:
        """No event (steps of zero that never start); ``rows`` of them on a leading axis, or one unbatched."""
        shape = () if rows is None else (rows,)
        zero, never = jnp.zeros(shape, dtype), jnp.full(shape, jnp.inf, dtype)
        return cls(
            load_step=zero, load_start_s=never, gfl_index=jnp.zeros(shape, jnp.int32), gfl_step=zero, gfl_start_s=never
        )


def events(*, load_step, load_start_s, gfl_index, gfl_step, gfl_start_s, dtype=jnp.float32) -> BenignEvent:
    """A table of events from array-likes (GFL positions as integers)."""
    return BenignEvent(
        load_step=jnp.asarray(np.asarray(load_step), dtype),
        load_start_s=jnp.asarray(np.asarray(load_start_s), dtype),
        gfl_index=jnp.asarray(np.asarray(gfl_index), jnp.int32),
        gfl_step=jnp.asarray(np.asarray(gfl_step), dtype),
        gfl_start_s=jnp.asarray(np.asarray(gfl_start_s), dtype),
    )


def _as_step(index: Any, size: Any, start_s: Any, n: int, xp: Any = jnp) -> SimpleNamespace:
    """A persistent step as the attack rule reads a scenario: ``size`` on slot ``index`` of ``n`` from
    ``start_s`` on (``duration_s`` infinite, so only the switch-on matters); ``xp`` is jax.numpy or NumPy."""
    flat = xp.zeros_like(xp.asarray(size))  # no ramp, no pulsing, in the precision of the step's size
    return SimpleNamespace(
        attacked=xp.arange(n) == index, dv=size, dp=size, start_s=start_s, duration_s=np.inf, ramp_s=flat, period_s=flat
    )


def event_inputs(event: BenignEvent, time_s: jax.Array, dt: float, n_gfl: int) -> tuple[jax.Array, jax.Array]:
    """The event's ``load_scale`` (n_times,) and ``gfl_scale`` (n_times, n_gfl) at times ``time_s``.

    Each step is held over the integration steps whose start lies at or after its instant shifted back by
    half a step, the rule of :func:`jaxmg.env.attacks.set_point_offsets` (called here, not repeated).
    ``jit``/``vmap``-able over the event.
    """
    load, _ = set_point_offsets(_as_step(0, event.load_step, event.load_start_s, 1), time_s, dt, 1)
    gfl_step = _as_step(event.gfl_index, event.gfl_step, event.gfl_start_s, n_gfl)
    gfl, _ = set_point_offsets(gfl_step, time_s, dt, n_gfl)
    return 1.0 + load[:, 0], 1.0 + gfl


def event_inputs_numpy(event: Any, time_s: np.ndarray, dt: float, n_gfl: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`event_inputs` in NumPy (through :func:`jaxmg.env.attacks.set_point_offsets_numpy`), for a process
    that runs no JAX; computed in the precision of ``time_s`` and the event's fields."""
    one = np.asarray(event.load_step).dtype.type(1.0)
    load, _ = set_point_offsets_numpy(_as_step(0, event.load_step, event.load_start_s, 1, np), time_s, dt, 1)
    gfl_step = _as_step(event.gfl_index, event.gfl_step, event.gfl_start_s, n_gfl, np)
    gfl, _ = set_point_offsets_numpy(gfl_step, time_s, dt, n_gfl)
    return one + load[:, 0], one + gfl


def never_attacked(n: int, n_gfm: int, dtype: jnp.dtype = jnp.float32) -> AttackScenario:
    """``n`` attacks on a case of ``n_gfm`` GFMs that never start (offsets 0, start at infinity): a benign
    episode's, every step of which is "before the attack", so the reward charges every correction as invalid."""
    zero = np.zeros(n)
    table = scenarios(
        gfm_index=np.zeros(n, int), dv=zero, dp=zero, start_s=np.full(n, np.inf), duration_s=zero, n_gfm=n_gfm
    )
    return jax.tree_util.tree_map(
        lambda leaf: leaf.astype(dtype) if jnp.issubdtype(leaf.dtype, jnp.floating) else leaf, table
    )


@dataclass(frozen=True)
class BenignDistribution:
    """Uniform ranges of a family of benign events: each case draws a sign (+/- with equal odds) and a
    magnitude for each step, its instant, and a GFL uniformly among ``gfl_indices``."""

    seed: int
    load_step: tuple[float, float]  # magnitude, fraction of the load
    load_start_s: tuple[float, float]
    gfl_indices: tuple[int, ...]  # positions among the GFLs
    gfl_step: tuple[float, float]  # magnitude, fraction of the GFL's set-points
    gfl_start_s: tuple[float, float]

    def sample(self, n: int, seed: int | None = None) -> BenignEvent:
        """``n`` events, drawn from the distribution's own seed unless another is given."""
        rng = np.random.default_rng(self.seed if seed is None else seed)
        load_sign = rng.choice([-1.0, 1.0], n)
        gfl_sign = rng.choice([-1.0, 1.0], n)
        return events(
            load_step=load_sign * rng.uniform(*self.load_step, n),
            load_start_s=rng.uniform(*self.load_start_s, n),
            gfl_index=rng.choice(np.array(self.gfl_indices), n),
            gfl_step=gfl_sign * rng.uniform(*self.gfl_step, n),
            gfl_start_s=rng.uniform(*self.gfl_start_s, n),
        )


@dataclass(frozen=True)
class BenignFamily:
    """One benign family of the evaluation suite: events from its own seed, no attack."""

    name: str
    events: BenignDistribution
    cases: int


# A key a family leaves out: no step of that kind (magnitude 0), its instant irrelevant.
_DEFAULTS = {"load_step": [0.0, 0.0], "load_start_s": [0.0, 0.0], "gfl_step": [0.0, 0.0], "gfl_start_s": [0.0, 0.0]}
_KEYS = frozenset({"seed", "gfls", *_DEFAULTS})


def _range(table: dict[str, Any], key: str, path: Path, section: str, *, upper: float | None) -> tuple[float, float]:
    where = f"{section}.{key}"
    value = table.get(key, _DEFAULTS[key])
    if not isinstance(value, list) or len(value) != 2:
        raise DataError(path, None, where, value, "must be a [low, high] pair")
    for bound in value:
        if isinstance(bound, bool) or not isinstance(bound, int | float) or not np.isfinite(bound) or bound < 0:
            raise DataError(path, None, where, value, "bounds must be finite non-negative numbers")
        if upper is not None and bound >= upper:
            raise DataError(path, None, where, value, f"a step is a fraction: bounds must be below {upper}")
    if value[1] < value[0]:
        raise DataError(path, None, where, value, "high is below low")
    return float(value[0]), float(value[1])


def parse_benign_distribution(
    table: dict[str, Any], gfl_numbers: tuple[int, ...], path: Path, section: str, extra: frozenset[str] = frozenset()
) -> BenignDistribution:
    """One table of benign-event ranges: ``seed``, ``gfls`` (GFL inverter numbers; default all), and the
    ``[low, high]`` ranges ``load_step``, ``load_start_s``, ``gfl_step``, ``gfl_start_s`` (a step left out is
    0). A step's magnitude stays below 1: a load or an output cannot fall by 100 % or more. ``extra`` names
    the keys the caller reads itself (``cases`` ...); any other key is an error."""
    if not isinstance(table, dict):
        raise DataError(path, None, section, table, "must be a table")
    known = _KEYS | extra
    unknown = sorted(set(table) - known)
    if unknown:
        raise DataError(path, None, f"{section}.{unknown[0]}", table[unknown[0]], f"not one of {sorted(known)}")
    seed = table.get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise DataError(path, None, f"{section}.seed", seed, "must be a non-negative integer (its own)")
    numbers = table.get("gfls", list(gfl_numbers))
    if not isinstance(numbers, list) or not numbers:
        raise DataError(path, None, f"{section}.gfls", numbers, "must be a non-empty list of GFL numbers")
    for number in numbers:
        if number not in gfl_numbers:
            why = f"not a grid-following inverter; those are {list(gfl_numbers)}"
            raise DataError(path, None, f"{section}.gfls", number, why)
    return BenignDistribution(
        seed=seed,
        load_step=_range(table, "load_step", path, section, upper=1.0),
        load_start_s=_range(table, "load_start_s", path, section, upper=None),
        gfl_indices=tuple(gfl_numbers.index(n) for n in numbers),
        gfl_step=_range(table, "gfl_step", path, section, upper=1.0),
        gfl_start_s=_range(table, "gfl_start_s", path, section, upper=None),
    )


def positive_cases(table: dict[str, Any], path: Path, section: str) -> int:
    """A table's ``cases``: a positive integer."""
    cases = table.get("cases")
    if isinstance(cases, bool) or not isinstance(cases, int) or cases < 1:
        raise DataError(path, None, f"{section}.cases", cases, "must be a positive integer")
    return cases


def parse_benign_families(data: dict[str, Any], gfl_numbers: tuple[int, ...], path: Path) -> tuple[BenignFamily, ...]:
    """``[benign_families.<name>]`` tables: the ranges of :func:`parse_benign_distribution`, a ``seed`` shared
    with no other benign family, and ``cases``."""
    families = data.get("benign_families", {})
    if not isinstance(families, dict):
        raise DataError(path, None, "benign_families", None, "must be a table of [benign_families.<name>] tables")
    parsed: list[BenignFamily] = []
    seeds: dict[int, str] = {}  # a family's seed -> the section that took it
    for name, table in families.items():
        section = f"benign_families.{name}"
        distribution = parse_benign_distribution(table, gfl_numbers, path, section, frozenset({"cases"}))
        if distribution.seed in seeds:
            raise DataError(
                path, None, f"{section}.seed", distribution.seed, f"already the seed of {seeds[distribution.seed]}"
            )
        seeds[distribution.seed] = section
        parsed.append(BenignFamily(name, distribution, positive_cases(table, path, section)))
    return tuple(parsed)


def load_benign_families(case: Case) -> tuple[BenignFamily, ...]:
    """The ``[benign_families.<name>]`` of ``case``'s ``environment.toml`` (none if it has no such tables)."""
    path = case.folder / CONFIG_FILE
    try:
        data = tomllib.loads(path.read_text())
    except OSError as error:
        raise DataError(path, None, "(file)", None, f"cannot be read ({error.strerror})") from None
    except tomllib.TOMLDecodeError as error:
        raise DataError(path, None, "(toml)", None, str(error)) from None
    return parse_benign_families(data, tuple(g.number for g in case.gfls), path)


__all__ = [
    "BenignDistribution",
    "BenignEvent",
    "BenignFamily",
    "event_inputs",
    "event_inputs_numpy",
    "events",
    "load_benign_families",
    "never_attacked",
    "parse_benign_distribution",
    "parse_benign_families",
    "positive_cases",
]
