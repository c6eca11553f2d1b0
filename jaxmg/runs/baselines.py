"""The classical baselines (the integral and the consensus controller) at their tuned or default gains."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from jaxmg.env.controllers import consensus_controller, integral_controller, microgrid_adjacency, no_control
from jaxmg.env.environment import EnvParams, MicrogridEnv
from jaxmg.errors import UsageError

# Gains used when no --baselines file is given: the integral controller's default, and the same error gain
# with a small consensus term (evaluate.tune_baselines picks both from training draws).
# Neither has the owners' voltage alarm (arming_level 0: always armed, jaxmg.env.arming).
DEFAULT_GAINS = {
    "integral": {"gain": 0.8, "arming_level": 0.0},
    "consensus": {"error_gain": 0.8, "consensus_gain": 0.1, "arming_level": 0.0},
}
# The plain integral controller (the default gain, always armed) is reported beside tuned gains: the tuning
# scores training draws of the test distribution, where the alarm pays, while under optimised drift the plain
# one is the stronger; each baseline is compared at its strongest.
PLAIN_INTEGRAL = "plain integral"


def load_gains(path: Path | None) -> dict[str, dict[str, float]]:
    """The baselines' gains: from evaluate.tune_baselines's JSON, else :data:`DEFAULT_GAINS`."""
    if path is None:
        return DEFAULT_GAINS
    try:
        data = json.loads(path.read_text())
        gains = {name: {key: data[name][key] for key in keys} for name, keys in DEFAULT_GAINS.items()}
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise UsageError(f"--baselines {path}: not a evaluate.tune_baselines file ({error!r})") from None
    for name, values in gains.items():
        for key, value in values.items():
            if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value) or value < 0:
                raise UsageError(f"--baselines {path}: {name}.{key} {value!r} must be a non-negative number")
    return gains


def baseline_controllers(
    case, env: MicrogridEnv, params: EnvParams, gains: dict[str, dict[str, float]]
) -> dict[str, tuple[MicrogridEnv, EnvParams, tuple]]:
    """No control, the integral and the consensus controller at ``gains`` (:func:`load_gains`), each as
    ``name: (env, params, (policy, carry))`` in the case's absolute-action ``env`` with its own alarm level; and,
    when the integral gains are not the default ones, the plain integral controller too (:data:`PLAIN_INTEGRAL`:
    the default gain, always armed)."""
    integral, consensus = dict(gains["integral"]), dict(gains["consensus"])
    for name, values in (("integral", integral), ("consensus", consensus)):
        if values["arming_level"] >= env.config.band:
            raise UsageError(
                f"--baselines: {name}.arming_level {values['arming_level']!r} must be below the band {env.config.band}"
            )
    integral_env, consensus_env = (env.with_arming_level(g.pop("arming_level")) for g in (integral, consensus))
    plain = DEFAULT_GAINS["integral"]
    plain_env = env.with_arming_level(plain["arming_level"])
    extra: dict[str, tuple[MicrogridEnv, EnvParams, tuple]] = {}
    if dict(gains["integral"]) != plain:
        extra[f"{PLAIN_INTEGRAL} (k {plain['gain']:g})"] = (
            plain_env,
            params,
            integral_controller(plain_env, params, gain=plain["gain"]),
        )
    return {
        "no control": (env, params, no_control(env)),
        f"integral (k {integral['gain']:g}{_alarm(integral_env)})": (
            integral_env,
            params,
            integral_controller(integral_env, params, gain=integral["gain"]),
        ),
        **extra,
        f"consensus (k {consensus['error_gain']:g}, c {consensus['consensus_gain']:g}{_alarm(consensus_env)})": (
            consensus_env,
            params,
            consensus_controller(
                consensus_env,
                params,
                microgrid_adjacency(case, env),
                error_gain=consensus["error_gain"],
                consensus_gain=consensus["consensus_gain"],
            ),
        ),
    }


def _alarm(env: MicrogridEnv) -> str:
    level = env.config.arming_level
    return f", alarm {level:.2%}" if level > 0 else ""
