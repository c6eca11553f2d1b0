"""Link faults: the corrections on their way from each owner to its GFM.

A correction arrives ``correction_delay`` control steps after it was sent (no correction before the first one
arrives), and with ``correction_drop_prob`` each step the correction due is lost and the GFM keeps the last one
it received (gymnax's sticky action, per agent). Every fault is per agent (``(n_agents,)``) and a leaf, like the
meters' (:mod:`jaxmg.env.meters`). With :meth:`LinkFaults.none` the GFM applies what was sent, to the bit.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
from flax import struct

# The longest delay of a correction on its way to the GFM, in control steps (the link's buffer holds this many
# past corrections besides the current one).
MAX_CORRECTION_DELAY = 3


class LinkFaults(struct.PyTreeNode):
    """The links' faults of every owner, each ``(n_agents,)``."""

    correction_delay: jax.Array  # int32, control steps (0..MAX_CORRECTION_DELAY): age of the correction applied
    correction_drop_prob: jax.Array  # probability per step that the correction is lost (the GFM keeps the last one)

    @classmethod
    def none(cls, n_agents: int, dtype: jnp.dtype = jnp.float32) -> LinkFaults:
        """Healthy links: every correction arrives at once."""
        return cls(correction_delay=jnp.zeros(n_agents, jnp.int32), correction_drop_prob=jnp.zeros(n_agents, dtype))

    def check(self, n_agents: int) -> None:
        """Shapes and dtypes, at the boundary (values are not checked: they may be traced)."""
        chex.assert_shape([self.correction_delay, self.correction_drop_prob], (n_agents,))
        chex.assert_type(self.correction_delay, jnp.int32)
        if not jnp.issubdtype(jnp.asarray(self.correction_drop_prob).dtype, jnp.floating):
            raise TypeError(f"Faults.correction_drop_prob must be floating point, is {self.correction_drop_prob.dtype}")


class LinkState(struct.PyTreeNode):
    """What the links carry: the corrections sent, the one each GFM holds, and the neighbours' corrections each
    owner heard last over the consensus base's link (:class:`jaxmg.env.actions.ConsensusBase`)."""

    sent: jax.Array  # (n_agents, MAX_CORRECTION_DELAY + 1) the corrections sent, newest first, action units
    applied: jax.Array  # (n_agents,) the correction each GFM holds (the last one that reached it), action units
    heard: jax.Array  # (n_agents, n_agents) receiver i, sender j: the last correction i heard from j, action units

    @classmethod
    def idle(cls, n_agents: int, dtype: jnp.dtype) -> LinkState:
        """Nothing sent yet, nothing applied, nothing heard (a correction is 0 before its owner's first)."""
        zeros = jnp.zeros(n_agents, dtype)
        sent = jnp.zeros((n_agents, MAX_CORRECTION_DELAY + 1), dtype)
        return cls(sent=sent, applied=zeros, heard=jnp.zeros((n_agents, n_agents), dtype))


def deliver(link: LinkState, faults: LinkFaults, correction: jax.Array, key: jax.Array) -> LinkState:
    """The links after each owner sends ``correction`` (n_agents,): its GFM's correction this interval is the
    one sent ``correction_delay`` steps ago, unless this step's delivery is lost (drawn from ``key``)."""
    sent = jnp.concatenate([correction[:, None], link.sent[:, :-1]], axis=1)
    delay = jnp.clip(faults.correction_delay, 0, MAX_CORRECTION_DELAY)
    arrived = jnp.take_along_axis(sent, delay[:, None], axis=1)[:, 0]
    drop_prob = faults.correction_drop_prob
    dropped = jax.random.uniform(key, correction.shape, drop_prob.dtype) < drop_prob
    return link.replace(sent=sent, applied=jnp.where(dropped, link.applied, arrived))


__all__ = ["MAX_CORRECTION_DELAY", "LinkFaults", "LinkState", "deliver"]
