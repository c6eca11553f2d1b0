"""Rollouts of controllers over attack cases and the recovery judgement on them (the paper's rule)."""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np

from jaxmg.env.attacks import AttackScenario, TestFamily
from jaxmg.env.environment import EnvParams, MicrogridEnv, with_faults
from jaxmg.env.recovery import frequency_inside_band, recovered_mask
from jaxmg.env.rollout import Trajectory, run_episode


def criterion_inside(
    env: MicrogridEnv, trajectory: Trajectory, criterion: str = "voltage", base_hz: float | None = None
) -> np.ndarray | None:
    """(cases, T) bool: what ``criterion`` judges besides the voltage band (None for ``"voltage"``); the frequency
    band is the case's ``[evaluation] frequency_band_hz``, around ``base_hz``."""
    if criterion == "voltage":
        return None
    if criterion != "voltage_and_frequency" or env.config.frequency_band_hz is None or base_hz is None:
        raise ValueError(f"criterion {criterion!r} needs the case's frequency band and base frequency")
    return frequency_inside_band(np.asarray(trajectory.frequency), base_hz, env.config.frequency_band_hz)


def recovered(
    env: MicrogridEnv,
    params: EnvParams,
    trajectory: Trajectory,
    scenario: AttackScenario,
    criterion: str = "voltage",
    base_hz: float | None = None,
    agents: Sequence[int] | None = None,
) -> np.ndarray:
    """(cases,) bool: the recovery rule on JAX rollouts (a case whose solve failed is not recovered), judged by
    ``criterion`` (``"voltage"``, or ``"voltage_and_frequency"`` with the case's base frequency ``base_hz``) on
    the buses of ``agents`` (None: every owner's)."""
    ratio = np.asarray(trajectory.voltage / params.v_steady)  # (cases, T, agents, 3, 3)
    if agents is not None:
        ratio = ratio[:, :, list(agents)]
    inside = recovered_mask(
        ratio,
        np.asarray(scenario.first_start_s),
        env.config.control_interval_s,
        float(params.band),
        criterion_inside(env, trajectory, criterion, base_hz),
    )
    return inside & np.all(np.asarray(trajectory.converged), axis=1)


def rollouts(env, params, scenarios: AttackScenario, policy, carry) -> Trajectory:
    return jax.jit(jax.vmap(lambda s: run_episode(env, params, s, policy, carry)))(scenarios)


def summarize(env, params, scenarios, trajectory: Trajectory) -> dict:
    total = np.asarray(trajectory.reward).sum(axis=1)  # (cases, agents)
    global_total = total.sum(axis=1)
    before = np.asarray(trajectory.attacked) == 0
    action = np.abs(np.asarray(trajectory.action))
    return {
        "recovery_rate": float(recovered(env, params, trajectory, scenarios).mean()),
        "reward_global": {
            "mean": float(global_total.mean()),
            "std": float(global_total.std()),
            "median": float(np.median(global_total)),
            "p5": float(np.percentile(global_total, 5)),
        },
        "reward_per_agent_mean": {n: float(total[:, k].mean()) for k, n in enumerate(env.microgrid_names)},
        "mean_abs_action_before_attack": float(action[before].mean()) if before.any() else 0.0,
        "converged": bool(np.all(np.asarray(trajectory.converged))),
    }


def family_inputs(params: EnvParams, family: TestFamily, cases: int | None = None) -> tuple[EnvParams, AttackScenario]:
    """A family's environment parameters (its faults) and its attacks (``cases`` of them, default its own)."""
    return with_faults(params, params.faults, **dict(family.faults)), family.attacks.sample(cases or family.cases)
