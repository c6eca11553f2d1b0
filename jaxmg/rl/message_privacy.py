"""Differential privacy of the learned messages: clipped messages, Gaussian noise, and the epsilon a reading spends.

What a message reveals is its sender's reading. The unit of privacy here is one reading of one owner (the
voltages of its buses at one control interval, event-level DP): two runs are neighbours when one reading
differs, whatever its value. A sender clips every message to the L2 norm ``clip_norm`` and adds Gaussian
noise of standard deviation ``noise_multiplier * 2 clip_norm`` to every entry (twice the clip norm: the L2
sensitivity of a clipped message to a replaced reading), drawn anew for every message it sends: while
collecting, at every gradient step that recomputes it, and once deployed.

**Releases of one reading over a training run.** While collecting, a reading is encoded one interval after
it (a message one interval late) and two intervals after it (a message two late): at most two releases.
Every gradient step recomputes the messages of the batch's transitions, and a reading is encoded in at most
three stored transitions (as the next observation's one-interval-old reading, as the observation's
one-interval-old and the next observation's two-interval-old, and as the observation's two-interval-old),
at most twice in one of them. So each gradient step is counted as a Poisson-sampled Gaussian mechanism: the
reading's transitions are in the batch with probability at most ``min(1, 3 batch / filled)`` (``filled``
the transitions the buffer holds then; a batch drawn with replacement counted as Poisson sampling, as DP-SGD
accounting customarily does), and an inclusion releases two messages (a Gaussian of multiplier
``noise_multiplier / sqrt(2)``). The oldest readings are the ones sampled most: the epsilon reported is
theirs, an upper bound for every reading of the run. The accounting is Google's ``dp_accounting`` (its RDP
accountant), as for the shared critics (:mod:`jaxmg.rl.privacy`).

The gradients that flow back from a receiver's losses to the sender's encoder are not covered: they carry
the receiver's information to the sender, and are a channel of their own.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import optax

# A reading is encoded in at most this many stored transitions, and at most twice in one of them.
TRANSITIONS_PER_READING = 3
RELEASES_PER_INCLUSION = 2
COLLECTION_RELEASES = 2  # one interval after the reading, and two when the message is late
# The training's sampling rates are grouped into bins whose highest rate is at most this factor above their
# lowest (each bin counted at its highest rate: an upper bound, and one accountant event per bin).
RATE_BIN_FACTOR = 1.1
LARGEST_NOISE_MULTIPLIER = 1e4  # a budget that needs more noise is refused (its messages would carry nothing)
MIN_NORM = 1e-12  # the norm below which a message counts as of this norm (no clipping, a finite gradient)


def privatize(messages: jax.Array, key: jax.Array, clip_norm: float, noise_multiplier: float) -> jax.Array:
    """Every message clipped to the L2 norm ``clip_norm`` plus Gaussian noise of ``noise_multiplier * 2 clip_norm``.

    Args:
      messages: (..., size) the messages as encoded.
      key: the noise's key.
      clip_norm: the largest L2 norm a message keeps.
      noise_multiplier: the noise's standard deviation in units of the sensitivity ``2 clip_norm`` (0: none).
    Returns:
      (..., size) the messages as sent.
    """
    # A message of exactly zero (a reading at its steady state through an encoder without bias yet) has a norm
    # whose gradient is 0/0: the safe norm's is 0 there.
    norms = optax.safe_norm(messages, MIN_NORM, axis=-1, keepdims=True)
    clipped = messages * jnp.minimum(1.0, clip_norm / norms)
    if noise_multiplier <= 0.0:
        return clipped
    std = noise_multiplier * 2.0 * clip_norm
    return clipped + std * jax.random.normal(key, messages.shape, messages.dtype)


@dataclass(frozen=True)
class ReleaseSchedule:
    """What a training run does that decides how often a reading is released (``TrainConfig.release_schedule``)."""

    n_envs: int  # transitions the buffer gains per iteration
    exploring_iterations: int  # the first iterations, without updates
    iterations: int
    updates_per_iteration: int
    batch_size: int
    capacity: int  # the buffer's slots

    def sampling_rates(self) -> list[tuple[float, int]]:
        """``(rate, updates)`` bins of the learning iterations: the probability that a reading's transitions are
        in a batch (the bin's highest) and the gradient steps the bin holds."""
        bins: list[tuple[float, int]] = []
        first = self.exploring_iterations
        while first < self.iterations:
            rate = self._rate(first)
            last = first + 1
            while last < self.iterations and rate <= RATE_BIN_FACTOR * self._rate(last):
                last += 1
            bins.append((rate, (last - first) * self.updates_per_iteration))
            first = last
        return bins

    def _rate(self, iteration: int) -> float:
        filled = min(self.capacity, self.n_envs * (iteration + 1))  # the iteration's transitions are in
        return min(1.0, TRANSITIONS_PER_READING * self.batch_size / filled)


def _accountant():
    import dp_accounting
    from dp_accounting import rdp

    # The RDP accountant warns of every order whose series does not converge and leaves it out; the orders left
    # give a valid bound.
    logging.getLogger("absl").setLevel(logging.ERROR)
    return dp_accounting, rdp.RdpAccountant()


def training_epsilon(noise_multiplier: float, schedule: ReleaseSchedule, delta: float) -> float:
    """The epsilon at ``delta`` that one reading spends over a training run of ``schedule`` (module docstring);
    inf without noise."""
    if noise_multiplier <= 0.0:
        return math.inf
    dp_accounting, accountant = _accountant()
    accountant.compose(dp_accounting.GaussianDpEvent(noise_multiplier), COLLECTION_RELEASES)
    inclusion = dp_accounting.GaussianDpEvent(noise_multiplier / math.sqrt(RELEASES_PER_INCLUSION))
    for rate, updates in schedule.sampling_rates():
        accountant.compose(dp_accounting.PoissonSampledDpEvent(rate, inclusion), updates)
    return float(accountant.get_epsilon(delta))


def deployed_epsilon(noise_multiplier: float, delta: float) -> float:
    """The epsilon at ``delta`` that one reading spends once deployed (its at most two messages); inf without
    noise."""
    if noise_multiplier <= 0.0:
        return math.inf
    dp_accounting, accountant = _accountant()
    accountant.compose(dp_accounting.GaussianDpEvent(noise_multiplier), COLLECTION_RELEASES)
    return float(accountant.get_epsilon(delta))


def noise_multiplier_for(epsilon: float, schedule: ReleaseSchedule, delta: float) -> float:
    """The smallest noise multiplier (to 1 %) whose :func:`training_epsilon` is at most ``epsilon``."""
    if not epsilon > 0 or not math.isfinite(epsilon):
        raise ValueError(f"epsilon {epsilon!r}: must be a positive finite number")
    low, high = 0.05, 1.0
    if training_epsilon(low, schedule, delta) <= epsilon:
        return low
    while training_epsilon(high, schedule, delta) > epsilon:
        if high >= LARGEST_NOISE_MULTIPLIER:
            raise ValueError(f"epsilon {epsilon:g}: needs a noise multiplier above {LARGEST_NOISE_MULTIPLIER:g}")
        low, high = high, 2.0 * high
    while high / low > 1.01:
        middle = math.sqrt(low * high)
        low, high = (middle, high) if training_epsilon(middle, schedule, delta) > epsilon else (low, middle)
    return high


__all__ = [
    "ReleaseSchedule",
    "deployed_epsilon",
    "noise_multiplier_for",
    "privatize",
    "training_epsilon",
]
