"""The recovery rule: when a case counts as recovered, exactly, and a smooth surrogate of it for gradient search.

A case is *recovered* when, from :data:`RECOVERY_STEPS` control steps after the attack instant (a coordinated
attack's first one) to the episode's end, every observed phase voltage stays inside +-band of its pre-attack
value (and, for a family judged by ``voltage_and_frequency``, every GFM's frequency inside its band). The exact
rule (:func:`recovered_mask`) is the one every report uses; :func:`band_excess` is its smooth surrogate, zero
exactly where the rule holds with a margin, for the searches that need a gradient through the grid
(:mod:`jaxmg.env.oracle`).

The judged window (:func:`judged_steps`) is written once and serves both, on NumPy arrays and traced JAX
arrays alike.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# The paper's grace: the controller has 10 control steps (1 s) after the attack to bring the bus back.
RECOVERY_STEPS = 10


def judged_steps(first_start_s, interval_s: float, steps: int):
    """(..., steps) bool: the observations (at the end of each control interval) that the rule judges, for
    attacks whose first instant is ``first_start_s`` (...,): those from :data:`RECOVERY_STEPS` intervals after it.
    NumPy in, NumPy out; a JAX array (traced or not) in, a JAX array out."""
    time = (np.arange(steps) + 1) * interval_s
    return time >= first_start_s[..., None] + RECOVERY_STEPS * interval_s


def inside_band(ratio: np.ndarray, band: float) -> np.ndarray:
    """(cases, T) bool from V/V_ss ``ratio`` (cases, T, ...): every observed phase within +-``band``."""
    return np.all(np.abs(ratio - 1.0) <= band, axis=tuple(range(2, ratio.ndim)))


def frequency_inside_band(frequency_pu: np.ndarray, base_hz: float, band_hz: float) -> np.ndarray:
    """(cases, T) bool from per-unit GFM frequencies (cases, T, n_gfm): every GFM within +-``band_hz`` of nominal."""
    return np.all(np.abs(np.asarray(frequency_pu) - 1.0) * base_hz <= band_hz, axis=-1)


def recovered_mask(
    ratio: np.ndarray, start_s: np.ndarray, interval_s: float, band: float, also_inside: np.ndarray | None = None
) -> np.ndarray:
    """(cases,) bool from V/V_ss ``ratio`` (cases, T, ...) observed at the end of each interval: inside
    +-``band`` at every judged observation (:func:`judged_steps` of the attack instants ``start_s``);
    ``also_inside`` (cases, T), if given, must hold there too (a frequency band)."""
    inside = inside_band(ratio, band)
    if also_inside is not None:
        inside = inside & also_inside
    judged = judged_steps(np.asarray(start_s), interval_s, inside.shape[1])
    return np.all(inside | ~judged, axis=1)


def band_excess(deviation: jax.Array, judged: jax.Array, band: float | jax.Array, margin: float = 0.8) -> jax.Array:
    """The smooth surrogate of one case: the sum over judged steps of ``(max(|deviation| - margin band, 0) /
    band)^2`` over every entry of ``deviation`` (T, ...) (V/V_ss - 1 per observed phase, or a frequency deviation
    with its own band). 0 exactly when every judged entry is inside ``margin`` times the band, so a minimiser
    that reaches 0 also meets the exact rule with room to spare; its gradient is continuous."""
    mask = judged.reshape(judged.shape + (1,) * (deviation.ndim - judged.ndim))
    excess = jax.nn.relu(jnp.abs(deviation) - margin * band) / band
    return jnp.sum(jnp.where(mask, excess**2, 0.0))


def band_violation(worst_share: jax.Array, judged: jax.Array, sharpness: float = 0.1) -> jax.Array:
    """The adversary's smooth surrogate of one case: ``sum_t judged_t sharpness softplus((s_t - 1) / sharpness)``,
    ``s_t`` the worst observed phase's deviation at step t in band units (T,). It grows with every judged step
    outside the band and with its depth there (slope 1 beyond the band), and keeps a gradient inside it, so an
    ascent from an attack the controller absorbs still finds the direction that pushes the bus out."""
    return jnp.sum(jnp.where(judged, sharpness * jax.nn.softplus((worst_share - 1.0) / sharpness), 0.0))


__all__ = [
    "RECOVERY_STEPS",
    "band_excess",
    "band_violation",
    "frequency_inside_band",
    "inside_band",
    "judged_steps",
    "recovered_mask",
]
