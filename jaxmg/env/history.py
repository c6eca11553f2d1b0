"""The observation history: the last ``observation_history`` readings of every owner's meters, newest first.

A memoryless policy that sees one reading cannot tell a voltage that is moving from one that has settled; a
few past readings let it see the trend (and, through them, a late link's effect). Before an episode's first
step the grid has been at its steady state, so every earlier reading is the first one.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


class ReadingHistory(struct.PyTreeNode):
    """The readings an owner observes, V / V_ss: the newest, and the ``length - 1`` before it, newest first."""

    newest: jax.Array  # (n_agents, buses, 3) the reading delivered last
    older: jax.Array  # (n_agents, length - 1, buses, 3) the readings before it, newest first

    @property
    def readings(self) -> jax.Array:
        """(n_agents, length, buses, 3) every reading, newest first."""
        return jnp.concatenate([self.newest[:, None], self.older], axis=1)

    def flat(self) -> jax.Array:
        """(n_agents, length * buses * 3): the readings as an observation's voltage entries, newest first."""
        return self.readings.reshape(self.newest.shape[0], -1)


def start_history(first: jax.Array, length: int) -> ReadingHistory:
    """A history of ``length`` (static, at least 1) copies of an episode's ``first`` reading (n_agents, buses, 3)."""
    return ReadingHistory(newest=first, older=jnp.repeat(first[:, None], length - 1, axis=1))


def push(history: ReadingHistory, reading: jax.Array) -> ReadingHistory:
    """``history`` with ``reading`` (n_agents, buses, 3) as its newest entry and its oldest dropped."""
    return ReadingHistory(newest=reading, older=history.readings[:, : history.older.shape[1]])


__all__ = ["ReadingHistory", "push", "start_history"]
