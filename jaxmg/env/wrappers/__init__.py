"""Adapters from :mod:`jaxmg.env.environment` to the Gymnasium and PettingZoo APIs (NumPy in, NumPy out)."""

from __future__ import annotations

from typing import Any

import numpy as np

from jaxmg.env.attacks import AttackScenario
from jaxmg.env.environment import EnvParams, MicrogridEnv


def agent_observation_bounds(env: MicrogridEnv) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of one agent's observation: voltage ratios in [0, 2], the previous action in [-1, 1]."""
    low = np.zeros(env.observation_size, np.float32)
    high = np.full(env.observation_size, 2.0, np.float32)
    if env.config.observe_previous_action:
        low[-1], high[-1] = -1.0, 1.0
    return low, high


def episode_scenario(params: EnvParams, rng: np.random.Generator, options: dict[str, Any] | None) -> AttackScenario:
    """``options["scenario"]`` if given, else an attack of the training pool drawn with ``rng``."""
    scenario = (options or {}).get("scenario")
    if scenario is None:
        pool = params.scenarios
        return pool.take(int(rng.integers(len(pool))))
    if not isinstance(scenario, AttackScenario):
        raise TypeError(f"options['scenario'] must be an AttackScenario, got {type(scenario).__name__}")
    return scenario
