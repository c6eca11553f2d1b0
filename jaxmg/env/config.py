"""The environment's settings of a case: its ``environment.toml``, read and checked.

``[timing]``, ``[action]``, ``[reward]`` and ``[evaluation]`` give :class:`EnvConfig`; ``[[attack_pool]]`` the
training attacks, ``[test_attacks]`` and ``[test_families.<name>]`` the held-out ones (parsed by
:mod:`jaxmg.env.attacks`; a family's ``faults`` must name faults of :mod:`jaxmg.env.faults`). Bad input is one
:class:`jaxmg.errors.DataError` line naming the file, the field and the value. The module sits in the
environment's layer, not beside the case's tables in :mod:`jaxmg.grid.case`, because what it checks (attacks,
faults, action modes, the alarm's filter) are the environment's concepts.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from jaxmg.env.actions import ACTION_MODES, ConsensusBase
from jaxmg.env.arming import filter_gain
from jaxmg.env.attacks import (
    AttackScenario,
    TestDistribution,
    TestFamily,
    parse_attack_pool,
    parse_test_distribution,
    parse_test_families,
)
from jaxmg.env.faults import FAULT_NAMES
from jaxmg.errors import DataError
from jaxmg.grid.case import Case

CONFIG_FILE = "environment.toml"


@dataclass(frozen=True)
class EnvConfig:
    """The environment's static settings (from the case's ``environment.toml``)."""

    case_name: str
    control_interval_s: float
    integration_step_s: float
    episode_steps: int
    v_correction_scale_pu: float
    observe_previous_action: bool
    action_mode: str  # one of ACTION_MODES: what an action means (module docstring)
    action_increment: float  # "incremental": the largest change of the correction per step, share of full scale
    invalid_action_weight: float
    voltage_weight: float
    band: float
    test_attacks: TestDistribution
    test_families: tuple[TestFamily, ...]  # the evaluation suite's held-out families (evaluate.benchmark)
    # +-Hz around the nominal frequency that a family judged by "voltage_and_frequency" must return inside
    # (``[evaluation] frequency_band_hz``; None when the case gives none, and then no family may ask for it)
    frequency_band_hz: float | None = None
    observation_history: int = 1  # readings of V / V_ss in an observation: the newest and the ones before it
    # pu of V / V_ss: an owner's corrections stay 0 until a bus's filtered deviation exceeds it (jaxmg.env.arming);
    # 0: always armed (the paper's). A controller's setting, not the case's: ``make(..., arming_level=)`` sets it.
    arming_level: float = 0.0
    arming_filter_s: float = 0.0  # s: the time constant of the alarm's low-pass (0: the newest reading alone)
    # The owners' consensus base controller under their increments (jaxmg.env.actions; None: none). A controller's
    # setting, not the case's: the trainer sets it (train.fedsac --consensus-base-gain).
    consensus_base: ConsensusBase | None = None

    @property
    def arming_alpha(self) -> float:
        """The alarm filter's gain per control step (jaxmg.env.arming.filter_gain)."""
        return filter_gain(self.control_interval_s, self.arming_filter_s)

    @property
    def steps_per_interval(self) -> int:
        return round(self.control_interval_s / self.integration_step_s)


def _positive(table: dict[str, Any], key: str, path: Path, section: str) -> float:
    value = table.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise DataError(path, None, f"{section}.{key}", value, "must be a positive number")
    return float(value)


def _section(data: dict[str, Any], name: str, path: Path) -> dict[str, Any]:
    if not isinstance(data.get(name), dict):
        raise DataError(path, None, name, None, "missing section")
    return data[name]


def load_env_config(case: Case) -> tuple[EnvConfig, AttackScenario]:
    """The environment settings and the training attack pool of ``case``."""
    path = case.folder / CONFIG_FILE
    if not path.is_file():
        raise DataError(path, None, "(file)", None, f"case {case.name} has no environment file")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise DataError(path, None, "(toml)", None, str(error)) from None
    timing, action, reward = (_section(data, name, path) for name in ("timing", "action", "reward"))
    interval = _positive(timing, "control_interval_s", path, "timing")
    step = _positive(timing, "integration_step_s", path, "timing")
    if abs(interval / step - round(interval / step)) > 1e-9 or step > interval:
        raise DataError(path, None, "timing.integration_step_s", step, f"must divide control_interval_s {interval}")
    episode_steps = timing.get("episode_steps")
    if isinstance(episode_steps, bool) or not isinstance(episode_steps, int) or episode_steps < 1:
        raise DataError(path, None, "timing.episode_steps", episode_steps, "must be a positive integer")
    observe = action.get("observe_previous_action")
    if not isinstance(observe, bool):
        raise DataError(path, None, "action.observe_previous_action", observe, "must be true or false")
    mode = action.get("mode", "absolute")
    if mode not in ACTION_MODES:
        raise DataError(path, None, "action.mode", mode, f"must be one of {list(ACTION_MODES)}")
    increment = _positive(action, "increment", path, "action") if "increment" in action else 1.0
    if increment > 1:
        raise DataError(path, None, "action.increment", increment, "is a share of the full correction: at most 1")
    band = _positive(reward, "band", path, "reward")
    if band >= 1:
        raise DataError(path, None, "reward.band", band, "is a fraction of the voltage: must be below 1")
    arming_filter_s = action.get("arming_filter_s", 0.0)
    if isinstance(arming_filter_s, bool) or not isinstance(arming_filter_s, int | float) or not arming_filter_s >= 0:
        raise DataError(path, None, "action.arming_filter_s", arming_filter_s, "must be a non-negative number of s")
    gfm_numbers = tuple(g.number for g in case.gfms)
    test_attacks = parse_test_distribution(data, gfm_numbers, path)  # first: the families inherit its keys
    families = parse_test_families(data, gfm_numbers, path)
    frequency_band_hz = None
    if "evaluation" in data:
        evaluation = _section(data, "evaluation", path)
        frequency_band_hz = _positive(evaluation, "frequency_band_hz", path, "evaluation")
    for family in families:
        if family.criterion == "voltage_and_frequency" and frequency_band_hz is None:
            raise DataError(
                path,
                None,
                f"test_families.{family.name}.criterion",
                family.criterion,
                "needs [evaluation] frequency_band_hz",
            )
    config = EnvConfig(
        case_name=case.name,
        control_interval_s=interval,
        integration_step_s=step,
        episode_steps=episode_steps,
        v_correction_scale_pu=_positive(action, "v_correction_scale_pu", path, "action"),
        observe_previous_action=observe,
        action_mode=mode,
        action_increment=increment,
        invalid_action_weight=_positive(reward, "invalid_action_weight", path, "reward"),
        voltage_weight=_positive(reward, "voltage_weight", path, "reward"),
        band=band,
        test_attacks=test_attacks,
        test_families=families,
        frequency_band_hz=frequency_band_hz,
        arming_filter_s=float(arming_filter_s),
    )
    for family in config.test_families:
        for name, value in family.faults:
            if name not in FAULT_NAMES:
                raise DataError(
                    path, None, f"test_families.{family.name}.faults.{name}", value, f"not one of {list(FAULT_NAMES)}"
                )
    return config, parse_attack_pool(data, gfm_numbers, path)


__all__ = ["CONFIG_FILE", "EnvConfig", "load_env_config"]
