"""The evaluation suite's figures: every test family of a case for every controller, the physically
recoverable share (a clairvoyant oracle) and the benign families' unnecessary actions."""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np

from jaxmg.env.attacks import TestFamily
from jaxmg.env.environment import EnvParams, MicrogridEnv
from jaxmg.env.events import BenignFamily, never_attacked
from jaxmg.env.oracle import best_corrections
from jaxmg.env.recovery import inside_band
from jaxmg.env.rollout import Trajectory, run_episode
from jaxmg.runs.evaluation import criterion_inside, family_inputs, recovered, rollouts


def family_metrics(
    env: MicrogridEnv,
    params: EnvParams,
    trajectory: Trajectory,
    scenarios,
    base_hz: float,
    criterion: str = "voltage",
) -> dict:
    """The suite's figures for one family and controller, from its rollouts (a failed solve is never a success).
    ``criterion`` is the family's: with ``"voltage_and_frequency"`` "inside the band" means the voltage band and
    the frequency band alike, for the recovery rate and the time-outside and re-entry figures."""
    interval = env.config.control_interval_s
    ratio = np.asarray(trajectory.voltage / params.v_steady)  # (cases, T, agents, inverters, 3)
    inside = inside_band(ratio, float(params.band))  # (cases, T)
    also = criterion_inside(env, trajectory, criterion, base_hz)
    if also is not None:
        inside = inside & also
    time = (np.arange(inside.shape[1]) + 1) * interval
    first_start = np.asarray(scenarios.first_start_s)
    after = time[None, :] > first_start[:, None]
    outside_after = ~inside & after
    # The first step from which every later observation is inside the band (T if it never settles inside).
    settled_from = inside.shape[1] - np.argmax(np.cumsum(~inside[:, ::-1], axis=1) > 0, axis=1)
    settled_from = np.where(np.all(inside, axis=1), 0, settled_from)
    attack_step = np.floor(first_start / interval).astype(int)
    reenters = settled_from < inside.shape[1]
    deviation = np.where(after[:, :, None, None, None], np.abs(ratio - 1.0), 0.0).max(axis=(1, 2, 3, 4))
    frequency = np.abs(np.asarray(trajectory.frequency) - 1.0).max(axis=(1, 2)) * base_hz
    total = np.asarray(trajectory.reward).sum(axis=(1, 2))
    before = np.asarray(trajectory.attacked) == 0
    action = np.abs(np.asarray(trajectory.action))
    steps_to_band = np.maximum(settled_from - attack_step, 0)[reenters]
    recovered_cases = recovered(env, params, trajectory, scenarios, criterion, base_hz)
    return {
        "recovery_rate": float(recovered_cases.mean()),
        "recovered_cases": recovered_cases.astype(int).tolist(),
        "mean_reward": float(total.mean()),
        "time_outside_band_s": float(outside_after.sum(axis=1).mean() * interval),
        "steps_to_reenter_band": float(steps_to_band.mean()) if steps_to_band.size else None,
        "never_reenter_rate": float(1.0 - reenters.mean()),
        "max_abs_dv_pu": float(deviation.mean()),
        "max_frequency_deviation_hz": float(frequency.mean()),
        "mean_abs_action_before_attack": float(action[before].mean()) if before.any() else 0.0,
        "converged": bool(np.all(np.asarray(trajectory.converged))),
    }


ORACLE_SEED = 0  # the oracle's random restarts: a search, not a draw of cases


def recoverability(
    env: MicrogridEnv, params: EnvParams, family, scenarios, rows: dict[str, dict], base_hz: float, steps: int
) -> dict:
    """Which of a family's cases are physically recoverable: those some controller of ``rows`` (the family's
    :func:`family_metrics` per controller) recovered, and those the clairvoyant oracle (:mod:`jaxmg.env.oracle`,
    ``steps`` Adam steps, 2 restarts) recovers among the rest. ``env`` takes absolute actions without the alarm
    and ``params`` carries no faults: the oracle meets the grid, not the family's meters and links. With the
    controllers' recovery over the recoverable cases (None where none is).

    ``oracle`` says whether the oracle ``"searched"`` the cases no controller recovered, was ``"not needed"``
    (every case was recovered) or was ``"skipped"`` (``steps`` 0). Skipped, whether the cases nobody recovered
    are recoverable is unknown: the recoverable rate, the oracle's count and the recovery of the recoverable
    cases are None, and only the share some controller recovered is given."""
    union = np.any([row["recovered_cases"] for row in rows.values()], axis=0)
    missed = np.flatnonzero(~union)
    if missed.size and steps == 0:
        return {
            "oracle": "skipped",
            "recoverable_rate": None,
            "recovered_by_a_controller_rate": float(union.mean()),
            "oracle_searched": 0,
            "oracle_recovered": None,
            "recovery_of_recoverable": dict.fromkeys(rows),
        }
    by_oracle = np.zeros_like(union)
    if missed.size:
        subset = scenarios.take(missed)
        band = None
        if family.criterion != "voltage":
            if env.config.frequency_band_hz is None:
                raise ValueError(
                    f"family {family.name}: criterion {family.criterion!r} needs the case's frequency band"
                )
            band = env.config.frequency_band_hz / base_hz

        def search(scenario, key):
            return best_corrections(env, params, scenario, key, steps=steps, frequency_band_pu=band)

        keys = jax.random.split(jax.random.key(ORACLE_SEED), missed.size)
        result = jax.jit(jax.vmap(search))(subset, keys)
        by_oracle[missed] = recovered(env, params, result.trajectory, subset, family.criterion, base_hz)
    recoverable = union | by_oracle
    return {
        "oracle": "searched" if missed.size else "not needed",
        "recoverable_rate": float(recoverable.mean()),
        "recovered_by_a_controller_rate": float(union.mean()),
        "oracle_searched": int(missed.size),
        "oracle_recovered": int(by_oracle.sum()),
        "recovery_of_recoverable": {
            name: (float(np.asarray(row["recovered_cases"])[recoverable].mean()) if recoverable.any() else None)
            for name, row in rows.items()
        },
    }


# A correction counts as an action when its magnitude exceeds this, pu: a tenth of the +-1 % band. Below it a
# correction cannot move a bus by more than about a tenth of the band (the GFM's Vset moves its own bus at most
# one for one), and it is under 2 % of an agent's +-6 % authority: a policy's idle jitter before an attack
# (its measured mean |action|: docs/results.md) stays below it, a reaction does not.
UNNECESSARY_CORRECTION_PU = 1e-3


def benign_rollouts(env: MicrogridEnv, params: EnvParams, events, policy, carry) -> Trajectory:
    """Episodes with the benign ``events`` (a table) and no attack at all, one per event, one ``jit``."""
    attacks = never_attacked(len(events), params.scenarios.dv.shape[-1], params.v_steady.dtype)
    run = jax.vmap(lambda attack, event: run_episode(env, params, attack, policy, carry, event=event))
    return jax.jit(run)(attacks, events)


def benign_metrics(params: EnvParams, trajectory: Trajectory, threshold: float = UNNECESSARY_CORRECTION_PU) -> dict:
    """The figures of one benign family and controller, from its rollouts. The correction is the sent action
    times the scale: a benign family has no communication fault, so it is also what the GFM applied."""
    correction = np.abs(np.asarray(trajectory.action)) * float(params.v_correction_scale)  # (cases, T, agents)
    ratio = np.asarray(trajectory.voltage / params.v_steady)
    return {
        "unnecessary_action_rate": float((correction.max(axis=(1, 2)) > threshold).mean()),
        "mean_abs_correction_pu": float(correction.mean()),
        "mean_reward": float(np.asarray(trajectory.reward).sum(axis=(1, 2)).mean()),
        "outside_band_rate": float((~inside_band(ratio, float(params.band))).any(axis=1).mean()),
        "converged": bool(np.all(np.asarray(trajectory.converged))),
    }


def benign_table(controllers: dict, families: Sequence[BenignFamily], cases: int | None) -> dict[str, dict[str, dict]]:
    """{family: {controller: :func:`benign_metrics`}} over the benign families, ``cases`` each (default: the
    family's own); ``controllers`` maps a name to (env, params, (policy, carry))."""
    table: dict[str, dict[str, dict]] = {}
    for family in families:
        events = family.events.sample(cases or family.cases)
        table[family.name] = {
            name: benign_metrics(params, benign_rollouts(env, params, events, *controller))
            for name, (env, params, controller) in controllers.items()
        }
        rates = ", ".join(f"{n} {r['unnecessary_action_rate']:.0%}" for n, r in table[family.name].items())
        print(f"{family.name} (benign): unnecessary actions {rates}", flush=True)
    return table


def suite_table(
    env: MicrogridEnv,
    params: EnvParams,
    case,
    controllers: dict,
    cases: int | None = None,
    report: bool = False,
    families: Sequence[TestFamily] | None = None,
) -> dict[str, dict[str, dict]]:
    """``{family: {controller: family_metrics}}`` for every family of the case (or those in ``families``) and
    every ``(policy, carry)`` in ``controllers``: one policy (a ``jaxmg.runs.trained.policy_fn``) on all
    families is ``{name: policy}``. With ``report`` one line per family names its best controller."""
    table: dict[str, dict[str, dict]] = {}
    for family in env.config.test_families if families is None else families:
        family_params, scenarios = family_inputs(params, family, cases)
        table[family.name] = {
            name: family_metrics(
                env,
                family_params,
                rollouts(env, family_params, scenarios, *controller),
                scenarios,
                case.base.frequency_hz,
                family.criterion,
            )
            for name, controller in controllers.items()
        }
        if report:
            best = max(table[family.name].items(), key=lambda item: item[1]["recovery_rate"])
            print(f"{family.name}: best {best[0]} {best[1]['recovery_rate']:.1%}", flush=True)
    return table


def out_of_vset_reach(family) -> bool:
    """Whether ``family`` (a :class:`jaxmg.env.attacks.TestFamily`) is beyond every Vset-only controller: its
    attacks offset Pset and its criterion judges the frequency (module docstring)."""
    return family.criterion == "voltage_and_frequency" and family.attacks.dp_magnitude[1] > 0.0


def normalised_scores(
    table: dict[str, dict[str, dict]], baseline: str = "no control", skip: Sequence[str] = ()
) -> dict[str, float | None]:
    """Per controller: the mean over families of its recovery gain over no control, as a share of what was
    left to gain. A family the grid survives without control does not count, nor one in ``skip`` (out of every
    controller's reach); None if no family counts."""
    scores: dict[str, list[float]] = {}
    for family, rows in table.items():
        floor = rows[baseline]["recovery_rate"]
        if floor >= 1.0 or family in skip:
            continue
        for name, row in rows.items():
            scores.setdefault(name, []).append((row["recovery_rate"] - floor) / (1.0 - floor))
    names = next(iter(table.values())).keys() if table else ()
    return {name: (float(np.mean(scores[name])) if name in scores else None) for name in names}
