"""The owner's voltage alarm: a supervisory controller that stays silent until its own meters see trouble.

Secondary voltage control in the field does not chase every wiggle of the voltage: tap changers and
supervisory schemes carry a deadband and a time filter, so that the ordinary changes of the operating point (a
load switched in, a cloud over a PV plant) and the meters' noise are left to the primary droops. Here each
owner's supervisory layer is *armed* the first time the filtered deviation of one of its buses exceeds an
arming level (pu of V / V_ss, ``EnvConfig.arming_level``), and stays armed to the episode's end (a latch: once
an attack may be under way, the correction must be free to follow it back and forth). Until then the
correction it sends is 0, whatever the controller computes.

The level is a setting of the controller, chosen on training draws (``evaluate.selection``): ``train.fedsac
--arming-level`` gives the level the trained agents are deployed behind (they train without it), and
``evaluate.tune_baselines --arming-levels`` searches it with the reference controllers' gains.

The filtered deviation of a bus is its observed V / V_ss averaged over its three phases, minus 1, through a
first-order low-pass of time constant ``[action] arming_filter_s`` (the case's meters):
``d <- d + alpha (mean_phases(V / V_ss) - 1 - d)``, ``alpha = 1 - exp(-control_interval_s / arming_filter_s)``
(0 s: the newest reading alone). Averaging and filtering divide a meter's independent noise by about 3.5 at the
shipped 0.2 s, so that noise inside the ordinary accuracy classes does not arm the alarm, at the price of a
step or two of reaction. An owner sees only its own readings, so the alarm needs no communication; a spoofed
meter arms it as a real deviation would.

A level of 0 disables the alarm (always armed): the paper's setting, and every number is then unchanged.

:func:`alarm` is the one rule: the environment applies it to what every agent sends, over its
:class:`AlarmState` (:func:`sound_alarm`, :func:`silenced`, in :meth:`jaxmg.env.environment.MicrogridEnv.step_env`),
the reference controllers apply it to their own integrators, so that they do not wind up while silent
(:mod:`jaxmg.env.controllers`), and the GridLAB-D replay's owner federates apply it to the readings they receive
(:class:`validate.cosim.owner_policy.OwnerController`).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct


def filter_gain(control_interval_s: float, arming_filter_s: float) -> float:
    """The low-pass's ``alpha`` per control step (1: no filtering)."""
    return 1.0 if arming_filter_s <= 0 else 1.0 - math.exp(-control_interval_s / arming_filter_s)


def alarm(
    was_armed: jax.Array, filtered: jax.Array, readings: jax.Array, level: float, alpha: float
) -> tuple[jax.Array, jax.Array]:
    """(armed, filtered) after this step's readings: whether each owner's supervisory layer acts now, (n_agents,)
    bool, and the filtered deviation of each of its buses, (n_agents, buses).

    ``was_armed`` is the latch so far; ``filtered`` the buses' filtered deviations so far (0 at the steady
    state); ``readings`` (n_agents, buses, 3) the V / V_ss values each owner observes now (a padded bus reads 1
    and never arms); ``level`` the arming level (pu), 0 for always armed; ``alpha`` :func:`filter_gain`.
    """
    filtered = filtered + alpha * (jnp.mean(readings, axis=-1) - 1.0 - filtered)
    return was_armed | (level <= 0) | jnp.any(jnp.abs(filtered) > level, axis=-1), filtered


class AlarmState(struct.PyTreeNode):
    """Every owner's alarm: its latch and its buses' filtered deviations."""

    armed: jax.Array  # (n_agents,) bool: whether the owner's alarm has fired; latched
    filtered: jax.Array  # (n_agents, buses) the filtered bus deviations, pu

    @classmethod
    def initial(cls, n_agents: int, buses: int, level: float, dtype: jnp.dtype) -> AlarmState:
        """The alarms at an episode's start, at the steady state: armed only if always armed (``level`` 0)."""
        return cls(armed=jnp.full(n_agents, level <= 0), filtered=jnp.zeros((n_agents, buses), dtype))


def sound_alarm(state: AlarmState, readings: jax.Array, level: float, alpha: float) -> AlarmState:
    """The alarms after the owners observe ``readings`` (n_agents, buses, 3): :func:`alarm` on ``state``."""
    armed, filtered = alarm(state.armed, state.filtered, readings, level, alpha)
    return AlarmState(armed=armed, filtered=filtered)


def silenced(state: AlarmState, correction: jax.Array) -> jax.Array:
    """``correction`` (n_agents,) where the owner's alarm has fired, else 0."""
    return jnp.where(state.armed, correction, 0.0)


__all__ = ["AlarmState", "alarm", "filter_gain", "silenced", "sound_alarm"]
