"""Meter faults: what an owner observes of its buses' true V / V_ss.

Every fault is per agent (each field ``(n_agents,)``), so one owner's meters can fail alone, and every field is
a leaf, so a batch of environments can each carry its own. A reading is the true ratio plus Gaussian noise and
a constant bias (the meter's error), rounded to the meter's resolution, plus spoofed false data from
``spoof_start_s`` on and any searched false data (:class:`jaxmg.env.attacks.AttackSequences`); a dropped-out
reading (with ``dropout_prob`` each step) and a stuck meter (from ``stuck_start_s`` on) deliver the previous
reading instead. Only real buses are metered: a padded bus reads its true ratio, 1. With
:meth:`MeterFaults.none` every reading is the true ratio to the bit.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

PER_AGENT = (slice(None), None, None)  # an (n_agents,) field against (n_agents, buses, 3) readings


class MeterFaults(struct.PyTreeNode):
    """The meters' faults of every owner, each ``(n_agents,)``, floating point."""

    noise_std: jax.Array  # pu of V / V_ss: Gaussian noise on every observed phase voltage, drawn each step
    bias: jax.Array  # pu of V / V_ss: a constant offset on every observed phase voltage
    stuck_start_s: jax.Array  # s: readings after this time stay frozen at the last one delivered (inf: never)
    dropout_prob: jax.Array  # probability per step that the owner gets its previous (stale) reading again
    spoof_offset: jax.Array  # pu of V / V_ss: false data added to the owner's readings ...
    spoof_start_s: jax.Array  # s: ... from this time on (inf: never)
    meter_resolution_pu: jax.Array  # pu of V / V_ss: the meters report multiples of this (0: exact)

    @classmethod
    def none(cls, n_agents: int, dtype: jnp.dtype = jnp.float32) -> MeterFaults:
        """Healthy meters: every reading is the true ratio."""
        zeros = jnp.zeros(n_agents, dtype)
        never = jnp.full(n_agents, jnp.inf, dtype)
        return cls(
            noise_std=zeros,
            bias=zeros,
            stuck_start_s=never,
            dropout_prob=zeros,
            spoof_offset=zeros,
            spoof_start_s=never,
            meter_resolution_pu=zeros,
        )

    def check(self, n_agents: int) -> None:
        """Shapes and dtypes, at the boundary (values are not checked: they may be traced)."""
        for name in self.__dataclass_fields__:
            value = jnp.asarray(getattr(self, name))
            chex.assert_shape(value, (n_agents,))
            if not jnp.issubdtype(value.dtype, jnp.floating):
                raise TypeError(f"Faults.{name} must be floating point, is {value.dtype}")


def spoofing(faults: MeterFaults, time_s: jax.Array, integration_step_s: float) -> jax.Array:
    """(n_agents,) the spoofed false data on each owner's readings at ``time_s`` (0 before its spoofing begins)."""
    return jnp.where(time_s > faults.spoof_start_s - 0.5 * integration_step_s, faults.spoof_offset, 0.0)


def meter_noise(faults: MeterFaults, key: jax.Array, ratio: jax.Array) -> jax.Array:
    """Gaussian noise of each owner's ``noise_std`` (from ``key``), shaped like ``ratio`` (n_agents, buses, 3)."""
    return faults.noise_std[PER_AGENT] * jax.random.normal(key, ratio.shape, ratio.dtype)


def quantised(faults: MeterFaults, reading: jax.Array) -> jax.Array:
    """``reading`` (n_agents, buses, 3) rounded to the nearest multiple of each owner's ``meter_resolution_pu``
    (0: as it is): a meter, or its telemetry, that keeps a fixed number of digits."""
    resolution = faults.meter_resolution_pu[PER_AGENT]
    on = resolution > 0
    step = jnp.where(on, resolution, 1.0)  # off, nothing is divided by 0 (nor a NaN left in a gradient)
    return jnp.where(on, jnp.round(reading / step) * step, reading)


def held(
    faults: MeterFaults,
    reading: jax.Array,
    previous: jax.Array,
    key: jax.Array,
    time_s: jax.Array,
    integration_step_s: float,
) -> jax.Array:
    """``reading``, or ``previous`` for an owner whose reading dropped out (drawn from ``key``) or whose meters
    are stuck by ``time_s``."""
    stale = jax.random.uniform(key, faults.dropout_prob.shape, faults.dropout_prob.dtype) < faults.dropout_prob
    stuck = time_s > faults.stuck_start_s + 0.5 * integration_step_s
    return jnp.where((stale | stuck)[PER_AGENT], previous, reading)


def read_meters(
    faults: MeterFaults,
    ratio: jax.Array,
    previous: jax.Array,
    key: jax.Array,
    time_s: jax.Array,
    integration_step_s: float,
    real_buses: jax.Array | np.ndarray,
    *,
    hold: bool,
    false_data: jax.Array | float = 0.0,
) -> jax.Array:
    """What every owner observes of the true ``ratio`` V / V_ss at ``time_s``.

    Args:
        faults: the meters' faults.
        ratio: (n_agents, buses, 3) the true V / V_ss.
        previous: (n_agents, buses, 3) the reading delivered last, held on dropout or a stuck meter.
        key: typed PRNG key of this reading's noise and dropout.
        time_s: the reading's time, s.
        integration_step_s: the physics' step, s (the half-step rule of the fault instants).
        real_buses: (n_agents, buses) bool, which buses are real inverters (the rest read ``ratio``).
        hold: whether a reading may be held (False for the first reading of an episode: nothing to hold).
        false_data: searched false data added to the reading (broadcast against ``ratio``).
    Returns:
        (n_agents, buses, 3) the readings.
    """
    noise_key, dropout_key = jax.random.split(key)
    spoof = spoofing(faults, time_s, integration_step_s)
    reading = quantised(faults, ratio + meter_noise(faults, noise_key, ratio) + faults.bias[PER_AGENT])
    reading = reading + spoof[PER_AGENT] + false_data
    if hold:
        reading = held(faults, reading, previous, dropout_key, time_s, integration_step_s)
    return jnp.where(jnp.asarray(real_buses)[..., None], reading, ratio)


__all__ = ["MeterFaults", "held", "meter_noise", "quantised", "read_meters", "spoofing"]
