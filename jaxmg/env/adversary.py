"""Worst-case attacks by gradient through the grid: projected gradient ascent on free attack sequences against a
fixed controller.

A random test attack says little about resilience; the attack that hurts a controller most, within a budget,
says how much it tolerates. The grid here is differentiable, so the search runs through the true dynamics and
network solves (:func:`jaxmg.env.rollout.run_episode`) instead of training an adversary by trial.

**What the adversary controls** (an :class:`jaxmg.env.attacks.AttackSequences`, added by the environment to
whatever the case's own scenario does):

- set-point offsets on the GFMs the case attacks (with a ``coordinated`` budget on every GFM, those the case
  leaves alone over its whole window), one value per control interval, inside each GFM's attack window (the
  case's ``start_s`` to its end, by the attack rule's own half-step edges): with a Vset budget they *replace* the
  case's Vset offset (and with a Pset budget its Pset offset);
- false data on every owner's readings (V / V_ss of each real bus and phase) after the attack's first instant,
  on top of the case's own attack.

**Budgets** (:class:`AttackBudget`, from the case's ``[attack_budget]`` in ``environment.toml``): the largest
|Vset offset| and |Pset offset| (pu), the largest |false datum| on a reading (pu), the largest rate of change of a
set-point offset (pu/s: a slow drift that the owner's meters see late), and a stealth limit (every observed bus
stays inside 0.9 of the band for the first ``stealth_steps`` control steps after the attack starts, enforced by
a penalty and reported exactly). The rate limit is a parameterisation, not a penalty: an offset is the
clipped running sum of increments that each stay within ``rate x control interval``, and clipping keeps both
limits exactly (it never increases a step).

**Objective**: a smooth surrogate of the recovery rule (:func:`jaxmg.env.recovery.band_violation`: at every
judged observation, the softplus of how far the worst phase lies beyond the band, in band units), maximised by
signed gradient steps projected back onto the budget's box (PGD, Madry et al. 2018) from ``restarts`` starts
``vmap``ped: the first drives every set-point offset as fast as the rate allows toward the case's own sign and
sets the false data to 0, the others are drawn uniformly from the budget. Each result is judged by the exact
rule; a case whose network solve fails under an attack is reported as failed, never as broken.

The same starts, not optimised, are the *random attacks of the same budget* that the reports compare against.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxmg.env.attacks import AttackScenario, AttackSequences, set_point_offsets
from jaxmg.env.config import CONFIG_FILE
from jaxmg.env.environment import EnvParams, MicrogridEnv
from jaxmg.env.recovery import band_violation, judged_steps
from jaxmg.env.rollout import Trajectory, run_episode
from jaxmg.errors import DataError
from jaxmg.grid.case import Case

# Stealth: "inside the band" means inside this share of it, so that the exact check has room to pass.
STEALTH_SHARE_OF_BAND = 0.9
# An attack that breaks the controller ranks above any that does not, whatever their surrogates.
BROKEN_BONUS = 1e6
STEALTH_PENALTY = 100.0  # per (band unit)^2 beyond the stealth share, against a surrogate of order 1 per step


def _field_problem(name: str, value: Any) -> str | None:
    """Why ``value`` cannot be the budget's ``name`` (None if it can)."""
    if name == "coordinated":
        return None if isinstance(value, bool) else "must be true or false"
    if name == "stealth_steps":
        ok = isinstance(value, int) and not isinstance(value, bool) and value >= 0
        return None if ok else "must be a non-negative integer (control steps)"
    if isinstance(value, bool) or not isinstance(value, int | float) or math.isnan(value) or value < 0:
        return "must be a non-negative number"
    if name != "rate_pu_per_s" and not math.isfinite(value):
        return "must be finite"
    return None


class AttackBudget(struct.PyTreeNode):
    """How much the adversary may do (module docstring); 0 disables a channel, ``rate_pu_per_s`` inf is no limit.
    A pytree: its fields may be arrays with a leading axis (a grid of budgets, :func:`budget_grid`), and Python
    numbers are checked when it is built."""

    v_set_pu: float | jax.Array = 0.0
    p_set_pu: float | jax.Array = 0.0
    sensor_pu: float | jax.Array = 0.0
    rate_pu_per_s: float | jax.Array = math.inf
    stealth_steps: int | jax.Array = 0
    # True: the set-point offsets may reach every GFM over the case's attack window, not only the case's own.
    coordinated: bool | jax.Array = False

    def __post_init__(self) -> None:
        values = {name: getattr(self, name) for name in self.__dataclass_fields__}
        if not all(isinstance(v, int | float) for v in values.values()):
            return  # arrays or traced values: checked where they were built
        for name, value in values.items():
            problem = _field_problem(name, value)
            if problem:
                raise ValueError(f"{name} {value!r}: {problem}")
        problem = self.emptiness()
        if problem:
            raise ValueError(problem)

    def emptiness(self) -> str | None:
        """Why the budget allows nothing at all (None if it allows something)."""
        set_points = (self.v_set_pu > 0 or self.p_set_pu > 0) and self.rate_pu_per_s > 0
        return None if set_points or self.sensor_pu > 0 else "the budget allows nothing: no set-point or sensor budget"

    def describe(self) -> str:
        parts = [
            f"{name} {getattr(self, name):g}" for name in ("v_set_pu", "p_set_pu", "sensor_pu") if getattr(self, name)
        ]
        if self.rate_pu_per_s < math.inf and (self.v_set_pu or self.p_set_pu):
            parts.append(f"rate {self.rate_pu_per_s:g} pu/s")
        if self.stealth_steps:
            parts.append(f"stealth {self.stealth_steps} steps")
        if self.coordinated and (self.v_set_pu or self.p_set_pu):
            parts.append("every GFM")
        return ", ".join(parts)


def budget_grid(budgets: list[AttackBudget]) -> AttackBudget:
    """Budgets stacked on a leading axis, for :func:`search_grid` (each checked as it was built)."""
    return jax.tree_util.tree_map(lambda *values: jnp.asarray(values), *budgets)


def parse_attack_budget(table: dict[str, Any], path: Any, section: str = "attack_budget") -> AttackBudget:
    """A budget table of a case's ``environment.toml`` (a DataError names the file, the field and the value)."""
    for key, value in table.items():
        if key not in AttackBudget.__dataclass_fields__:
            raise DataError(
                path, None, f"{section}.{key}", value, f"not one of {sorted(AttackBudget.__dataclass_fields__)}"
            )
        problem = _field_problem(key, value)
        if problem:
            raise DataError(path, None, f"{section}.{key}", value, problem)
    # TOML values, each checked by _field_problem above
    fields: dict[str, Any] = {
        key: float(v) if key not in ("stealth_steps", "coordinated") else v for key, v in table.items()
    }
    try:
        return AttackBudget(**fields)
    except ValueError as error:
        raise DataError(path, None, section, table, str(error)) from None


def load_attack_budgets(case: Case) -> dict[str, AttackBudget]:
    """The named budgets of a case (``[attack_budgets.<name>]`` in its ``environment.toml``; none: empty)."""
    path = case.folder / CONFIG_FILE
    data = tomllib.loads(path.read_text())
    tables = data.get("attack_budgets", {})
    if not isinstance(tables, dict):
        raise DataError(path, None, "attack_budgets", tables, "must be tables [attack_budgets.<name>]")
    budgets = {}
    for name, table in tables.items():
        if not isinstance(table, dict):
            raise DataError(path, None, f"attack_budgets.{name}", table, "must be a table")
        budgets[name] = parse_attack_budget(table, path, f"attack_budgets.{name}")
    return budgets


class SearchResult(struct.PyTreeNode):
    """The outcome of one case's search (every field per case when ``vmap``ped)."""

    sequences: AttackSequences  # the worst attack found
    objective: jax.Array  # () its surrogate
    recovered: jax.Array  # () bool: the controller recovered from it anyway (exact rule)
    converged: jax.Array  # () bool: every network solve of its episode converged
    stealthy: jax.Array  # () bool: it met the stealth limit (vacuous at 0 steps)
    random_recovered: jax.Array  # (restarts,) bool: recovery under the unoptimised starts (random attacks)
    random_converged: jax.Array  # (restarts,) bool
    # () pu: where the controller settled under it, the worst observed phase's |V / V_ss - 1| at the episode's end
    settled: jax.Array
    trajectory: Trajectory  # the episode under the worst attack


def _windows(env: MicrogridEnv, scenario: AttackScenario) -> tuple[jax.Array, jax.Array]:
    """(T, n_gfm) where each attacked GFM's set-points may be falsified (its attack window, by the attack rule at
    the first integration step of each interval) and (T,) where the readings may be (after the first instant)."""
    config = env.config
    start_of_interval = jnp.arange(config.episode_steps) * config.control_interval_s
    unit = scenario.replace(dv=jnp.ones_like(scenario.dv), ramp_s=jnp.zeros_like(scenario.ramp_s))
    unit = unit.replace(period_s=jnp.zeros_like(scenario.period_s))
    window = set_point_offsets(unit, start_of_interval, config.integration_step_s, scenario.dv.shape[-1])[0] > 0
    after = (start_of_interval + config.control_interval_s) > scenario.first_start_s
    return window, after


def _step_limit(budget: AttackBudget, magnitude, interval_s: float) -> jax.Array:
    """The box of one increment of a set-point offset: the rate limit, or (none) twice the magnitude."""
    return jnp.minimum(jnp.asarray(budget.rate_pu_per_s) * interval_s, 2.0 * jnp.asarray(magnitude))


def searched_scenario(scenario: AttackScenario, budget: AttackBudget) -> AttackScenario:
    """The scenario a searched attack's sequences add to: with a set-point budget the case's own offset on that
    channel is replaced by the searched one (its window, start and GFMs stay); a coordinated budget adds every
    GFM the case leaves alone, attacked over the case's whole window (its first start to its last end)."""
    first, last = scenario.first_start_s, jnp.max(jnp.where(scenario.attacked, scenario.end_s, -jnp.inf), axis=-1)
    added = jnp.asarray(budget.coordinated) & ~scenario.attacked
    return scenario.replace(
        attacked=scenario.attacked | added,
        dv=jnp.where(budget.v_set_pu > 0, 0.0, scenario.dv),
        dp=jnp.where(budget.p_set_pu > 0, 0.0, scenario.dp),
        start_s=jnp.where(added, first[..., None], scenario.start_s),
        duration_s=jnp.where(added, (last - first)[..., None], scenario.duration_s),
        ramp_s=jnp.where(added, 0.0, scenario.ramp_s),
        period_s=jnp.where(added, 0.0, scenario.period_s),
    )


@dataclasses.dataclass(frozen=True)
class _SearchProblem:
    """One case's search, set up: the scenario its sequences add to, where and how far they may reach, and
    the steps its recovery and its stealth are judged on."""

    env: MicrogridEnv
    params: EnvParams
    base: AttackScenario  # the searched scenario (searched_scenario)
    policy: Any
    carry: Any
    budget: AttackBudget
    window: jax.Array  # (T, n_gfm) 1 where each GFM's set-points may be falsified
    reading_mask: jax.Array  # (T, n_agents, max_inverters, 1) 1 where a reading may be
    boxes: dict[str, jax.Array]  # per sequence: the box of one raw value (an increment, or a sensor offset)
    judged: jax.Array  # (T,) bool: the steps recovery is judged on
    stealth: jax.Array  # (T,) bool: the steps the attack must stay inside the band on
    frequency_band_pu: float | None

    def sequences_of(self, raw: dict[str, jax.Array]) -> AttackSequences:
        """The attack sequences of raw increments: set-point offsets summed inside their window and clipped."""

        def offsets(increments: jax.Array, magnitude: float | jax.Array) -> jax.Array:
            return jnp.clip(jnp.cumsum(increments * self.window, axis=0), -magnitude, magnitude) * self.window

        return AttackSequences(
            v_set=offsets(raw["v_set"], self.budget.v_set_pu),
            p_set=offsets(raw["p_set"], self.budget.p_set_pu),
            sensor=raw["sensor"] * self.reading_mask,
        )

    def episode(self, raw: dict[str, jax.Array]) -> Trajectory:
        """The controller's episode under the attack of ``raw``."""
        # What EnvParams.replace does (a struct.dataclass, whose replace mypy does not see).
        attacked_params = dataclasses.replace(self.params, attack_sequences=self.sequences_of(raw))
        return run_episode(self.env, attacked_params, self.base, self.policy, self.carry)

    def worst_share(self, trajectory: Trajectory) -> jax.Array:
        """(T,) the worst observed phase's |V / V_ss - 1| per step, in band units (the frequency's too)."""
        params, T = self.params, self.env.config.episode_steps
        voltage = jnp.abs(trajectory.voltage / params.v_steady - 1.0).reshape(T, -1).max(axis=1) / params.band
        if self.frequency_band_pu is None:
            return voltage
        return jnp.maximum(voltage, jnp.abs(trajectory.frequency - 1.0).max(axis=1) / self.frequency_band_pu)

    def objective(self, raw: dict[str, jax.Array]) -> tuple[jax.Array, Trajectory]:
        """The surrogate the search ascends (band violation less the stealth penalty), with its episode."""
        trajectory = self.episode(raw)
        share = self.worst_share(trajectory)
        penalty = jnp.sum(jnp.where(self.stealth, jax.nn.relu(share - STEALTH_SHARE_OF_BAND) ** 2, 0.0))
        return band_violation(share, self.judged) - STEALTH_PENALTY * penalty, trajectory

    def judge(self, trajectory: Trajectory) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Whether the controller recovered (exact rule), every solve converged and the attack stayed stealthy."""
        share = self.worst_share(trajectory)
        inside = share <= 1.0
        converged = jnp.all(trajectory.converged)
        recovered = jnp.all(inside | ~self.judged) & converged
        stealthy = jnp.all(jnp.where(self.stealth, share <= 1.0, True))
        return recovered, converged, stealthy

    def rank_of(self, value: jax.Array, trajectory: Trajectory) -> jax.Array:
        """The surrogate, raised above every recovered attack's when the attack breaks the controller (solved,
        stealthy, not recovered): the search keeps the attacks that break it first, the worst of them next."""
        recovered, converged, stealthy = self.judge(trajectory)
        return value + jnp.where(~recovered & converged & stealthy, BROKEN_BONUS, 0.0)


def _search_problem(
    env: MicrogridEnv,
    params: EnvParams,
    scenario: AttackScenario,
    policy: Any,
    carry: Any,
    budget: AttackBudget,
    frequency_band_pu: float | None,
) -> _SearchProblem:
    """The search of one case ``scenario`` within ``budget``: its windows, boxes and judged steps."""
    config = env.config
    dtype = params.v_steady.dtype
    T, interval = config.episode_steps, config.control_interval_s
    base = searched_scenario(scenario, budget)
    window, after = _windows(env, base)
    reading_mask = (after[:, None, None, None] & jnp.asarray(env.inverter_mask)[None, ..., None]).astype(dtype)
    v_box = _step_limit(budget, budget.v_set_pu, interval).astype(dtype)
    p_box = _step_limit(budget, budget.p_set_pu, interval).astype(dtype)
    start_step = jnp.floor(scenario.first_start_s / interval + 1e-6).astype(jnp.int32)
    return _SearchProblem(
        env=env,
        params=params,
        base=base,
        policy=policy,
        carry=carry,
        budget=budget,
        window=window.astype(dtype),
        reading_mask=reading_mask,
        boxes={"v_set": v_box, "p_set": p_box, "sensor": jnp.asarray(budget.sensor_pu, dtype)},
        judged=judged_steps(scenario.first_start_s, interval, T),
        stealth=(jnp.arange(T) >= start_step) & (jnp.arange(T) < start_step + budget.stealth_steps),
        frequency_band_pu=frequency_band_pu,
    )


def _starts(problem: _SearchProblem, scenario: AttackScenario, key: jax.Array, restarts: int) -> dict[str, jax.Array]:
    """(restarts, ...) raw starts: the first a full-box step in the case's own directions, the rest uniform in
    the boxes, drawn from ``key``."""
    env, dtype = problem.env, problem.params.v_steady.dtype
    T, n_gfm = env.config.episode_steps, scenario.dv.shape[-1]
    boxes = problem.boxes
    shapes = {"v_set": (T, n_gfm), "p_set": (T, n_gfm), "sensor": (T, env.n_agents, env.max_inverters_per_agent, 3)}
    sign = jnp.sign(scenario.dv)[None, :] * jnp.ones((T, n_gfm), dtype)
    sign_p = jnp.sign(scenario.dp)[None, :] * jnp.ones((T, n_gfm), dtype)
    first = {
        "v_set": boxes["v_set"] * sign,
        "p_set": boxes["p_set"] * sign_p,
        "sensor": jnp.zeros(shapes["sensor"], dtype),
    }

    def drawn(k: jax.Array) -> dict[str, jax.Array]:
        ks = jax.random.split(k, len(shapes))
        return {
            name: boxes[name] * jax.random.uniform(kk, shape, dtype, -1.0, 1.0)
            for kk, (name, shape) in zip(ks, shapes.items(), strict=True)
        }

    starts = jax.vmap(drawn)(jax.random.split(key, restarts))
    return jax.tree_util.tree_map(lambda drawn_starts, f: drawn_starts.at[0].set(f), starts, first)


class AscentProblem(Protocol):
    """What :func:`signed_gradient_ascent` climbs: raw attack values in boxes (the ascent keeps every step inside
    them), a surrogate with its episode, and a rank that puts the attacks that break the controller first
    (:class:`_SearchProblem` is one; a search over other channels, such as a compromised owner's messages, brings
    its own)."""

    @property
    def boxes(self) -> dict[str, jax.Array]: ...

    def objective(self, raw: dict[str, jax.Array]) -> tuple[jax.Array, Any]: ...

    def rank_of(self, value: jax.Array, trajectory: Any) -> jax.Array: ...


def signed_gradient_ascent(
    problem: AscentProblem, raw: dict[str, jax.Array], steps: int
) -> tuple[dict[str, jax.Array], jax.Array, jax.Array]:
    """``steps`` projected signed-gradient steps from ``raw``: the best raw attack met, its rank and surrogate."""
    boxes = problem.boxes
    dtype = jax.tree_util.tree_leaves(raw)[0].dtype

    def keep_better(best, raw, value, trajectory):
        best_raw, best_rank, best_value = best
        rank = problem.rank_of(value, trajectory)
        better = rank > best_rank
        best_raw = jax.tree_util.tree_map(lambda b, r: jnp.where(better, r, b), best_raw, raw)
        return best_raw, jnp.where(better, rank, best_rank), jnp.where(better, value, best_value)

    def body(carry, k):
        raw, best = carry
        (value, trajectory), grad = jax.value_and_grad(problem.objective, has_aux=True)(raw)
        best = keep_better(best, raw, value, trajectory)  # the start itself is judged first
        # Step sizes fall linearly from a quarter of each box to a fortieth.
        share = 0.25 - (0.25 - 0.025) * k / max(steps - 1, 1)
        stepped = {name: raw[name] + share * boxes[name] * jnp.sign(grad[name]) for name in raw}
        raw = {name: jnp.clip(step, -boxes[name], boxes[name]) for name, step in stepped.items()}  # back into the boxes
        return (raw, best), None

    worst = jnp.asarray(-jnp.inf, dtype)
    (raw, best), _ = jax.lax.scan(body, (raw, (raw, worst, worst)), jnp.arange(steps, dtype=dtype))
    return keep_better(best, raw, *problem.objective(raw))  # the last update is judged too


def attack_search(
    env: MicrogridEnv,
    params: EnvParams,
    scenario: AttackScenario,
    policy,
    carry,
    budget: AttackBudget,
    key: jax.Array,
    *,
    steps: int = 100,
    restarts: int = 4,
    frequency_band_pu: float | None = None,
) -> SearchResult:
    """The worst attack on one case ``scenario`` within ``budget`` against the controller ``(policy, carry)``
    (as :func:`jaxmg.env.rollout.run_episode` takes it), by ``steps`` PGD steps from ``restarts`` starts drawn
    from ``key``; with ``frequency_band_pu`` the frequency band is judged too. ``vmap`` it over cases and
    ``jit`` it with everything but ``scenario`` and ``key`` closed over."""
    if steps < 1 or restarts < 1:
        raise ValueError(f"steps and restarts must be positive, got {steps} and {restarts}")
    problem = _search_problem(env, params, scenario, policy, carry, budget, frequency_band_pu)
    starts = _starts(problem, scenario, key, restarts)
    random_recovered, random_converged, _ = jax.vmap(lambda raw: problem.judge(problem.episode(raw)))(starts)
    found, ranks, values = jax.vmap(lambda raw: signed_gradient_ascent(problem, raw, steps))(starts)
    winner = jnp.argmax(ranks)
    best = jax.tree_util.tree_map(lambda leaf: leaf[winner], found)
    trajectory = problem.episode(best)
    recovered, converged, stealthy = problem.judge(trajectory)
    return SearchResult(
        sequences=problem.sequences_of(best),
        objective=values[winner],
        recovered=recovered,
        converged=converged,
        stealthy=stealthy,
        random_recovered=random_recovered,
        random_converged=random_converged,
        settled=jnp.max(jnp.abs(trajectory.voltage[-1] / params.v_steady - 1.0)),
        trajectory=trajectory,
    )


def search_grid(
    env: MicrogridEnv,
    params: EnvParams,
    cases: AttackScenario,
    policy,
    carry,
    budgets: AttackBudget,
    key: jax.Array,
    **options: Any,
) -> SearchResult:
    """:func:`attack_search` on every case of ``cases`` for every budget of ``budgets`` (:func:`budget_grid`):
    the cases ``vmap``ped, the budgets one after another in one compiled program (``lax.map``: a grid's
    gradients need no more memory than one budget's). Fields gain leading axes (budgets, cases); the worst
    trajectories are dropped (a grid reports rates)."""
    keys = jax.random.split(key, len(cases))

    def one_budget(budget: AttackBudget) -> SearchResult:
        search = jax.vmap(lambda scenario, k: attack_search(env, params, scenario, policy, carry, budget, k, **options))
        return search(cases, keys).replace(trajectory=None)

    return jax.lax.map(one_budget, budgets)


def summary(result: SearchResult) -> dict[str, float]:
    """Recovery under the worst attacks found and under the random ones, over a batch of cases (a ``vmap``ped
    :class:`SearchResult`), and where the controller settled under the worst ones (median and largest over the
    cases); an attack whose episode failed to solve counts as neither recovered nor broken."""
    recovered, converged = np.asarray(result.recovered), np.asarray(result.converged)
    random_recovered, random_converged = np.asarray(result.random_recovered), np.asarray(result.random_converged)
    settled = np.asarray(result.settled)[converged]
    return {
        "cases": int(recovered.size),
        "worst_case_recovery": float(recovered[converged].mean()) if converged.any() else float("nan"),
        "worst_case_failed_solves": int((~converged).sum()),
        "stealthy_share": float(np.asarray(result.stealthy).mean()),
        "random_recovery": float(random_recovered[random_converged].mean()) if random_converged.any() else float("nan"),
        "random_failed_solves": int((~random_converged).sum()),
        "worst_case_settled_median_pu": float(np.median(settled)) if settled.size else float("nan"),
        "worst_case_settled_max_pu": float(settled.max()) if settled.size else float("nan"),
    }


__all__ = [
    "BROKEN_BONUS",
    "STEALTH_PENALTY",
    "STEALTH_SHARE_OF_BAND",
    "AscentProblem",
    "AttackBudget",
    "SearchResult",
    "attack_search",
    "budget_grid",
    "load_attack_budgets",
    "parse_attack_budget",
    "search_grid",
    "searched_scenario",
    "signed_gradient_ascent",
    "summary",
]
