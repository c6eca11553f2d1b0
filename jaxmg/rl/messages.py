"""Learned messages between owners: what each owner tells its neighbours, and what each one hears.

Every control interval each owner encodes one of its own past readings into a message of ``message_size``
entries in (-1, 1) with a network of its own, and sends it to its neighbours over the case's communication
graph (the tie lines': :func:`jaxmg.env.controllers.microgrid_adjacency`). A message reaches its neighbours
one interval after the reading it encodes, or later on a slow link, or not at all. What an owner hears is
the mean of the messages that arrived and the share of its neighbours they came from, so a lost message
reads as silence, not as a value. Its actor and critics read that beside its own observation.

The reading a message encodes is taken from the sender's observation history (the readings before the
newest one), so a message needs no state of its own: the policy of every owner stays a function of the
current observations, and a message ``delay`` intervals late is the one encoded from the reading ``1 +
delay`` intervals old. A lost message is drawn per sender and receiver, independently every interval.

Because the messages are computed from observations that the replay buffer already holds, they are
recomputed at every gradient step with the current encoders, and the receivers' losses reach the senders'
encoders through them (DIAL, Foerster et al. 2016): an owner learns what to say from what its neighbours
make of it, and no owner ever sees another's readings.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxmg.env.actions import ConsensusBase
from jaxmg.rl.networks import MLP

# The hidden layer of each owner's message encoder.
ENCODER_HIDDEN = (32,)


class MessageEncoder(nn.Module):
    """One owner's message from one of its readings: an MLP with a tanh output, so every entry is in (-1, 1)."""

    size: int

    @nn.compact
    def __call__(self, reading: jax.Array) -> jax.Array:
        return jnp.tanh(MLP(ENCODER_HIDDEN, self.size)(reading))


class MessageChannel(struct.PyTreeNode):
    """The faults of the links that carry the messages: a message is lost with ``loss`` (per sender and
    receiver, every interval), and arrives ``delay`` intervals later than the interval after its reading with
    probability ``late`` (per sender, every interval; ``delay`` is static)."""

    loss: jax.Array  # () probability that a message does not arrive
    late: jax.Array  # () probability that a sender's messages arrive ``delay`` intervals late
    delay: int = struct.field(pytree_node=False, default=1)

    @classmethod
    def healthy(cls) -> MessageChannel:
        """Every message arrives one interval after its reading."""
        return cls(loss=jnp.float32(0.0), late=jnp.float32(0.0), delay=1)

    @classmethod
    def of(cls, loss: float, late: float, delay: int = 1) -> MessageChannel:
        return cls(loss=jnp.float32(loss), late=jnp.float32(late), delay=delay)


def base_over(base: ConsensusBase, channel: MessageChannel) -> ConsensusBase:
    """``base`` hearing its neighbours' corrections over ``channel``'s faults: the owners' corrections travel
    the links their messages do, lost and late alike."""
    return dataclasses.replace(base, loss=float(channel.loss), late=float(channel.late), delay=channel.delay)


def message_readings(obs: jax.Array, reading_width: int, age: jax.Array) -> jax.Array:
    """The reading ``age`` intervals old of every sender (0: the newest), taken from its observation history.

    Args:
      obs: (..., n_agents, obs) the normalised observations, newest reading first.
      reading_width: the entries of one reading.
      age: (..., n_agents) int, at least 1 and less than the history's length.
    Returns:
      (..., n_agents, reading_width).
    """
    offsets = age[..., None] * reading_width + jnp.arange(reading_width)
    return jnp.take_along_axis(obs, offsets, axis=-1)


def heard(messages: jax.Array, graph: jax.Array, arrived: jax.Array) -> jax.Array:
    """What every owner hears: the mean of its neighbours' messages that arrived, and the share that did.

    Args:
      messages: (..., n_agents, size) what each owner sent.
      graph: (n_agents, n_agents) 1 where receiver ``i`` listens to sender ``j``.
      arrived: (..., n_agents, n_agents) bool, whether sender ``j``'s message reached receiver ``i``.
    Returns:
      (..., n_agents, size + 1).
    """
    weights = graph * arrived.astype(messages.dtype)
    count = jnp.sum(weights, axis=-1)
    mean = jnp.einsum("...ij,...jk->...ik", weights, messages) / jnp.maximum(count, 1.0)[..., None]
    share = count / jnp.maximum(jnp.sum(graph, axis=-1), 1.0)
    return jnp.concatenate([mean, share[..., None]], axis=-1)


def heard_median(messages: jax.Array, graph: jax.Array, arrived: jax.Array) -> jax.Array:
    """What every owner hears under robust listening: entry by entry, the median of its neighbours' messages that
    arrived and of one silent (zero) message, and the share that arrived.

    The silent vote bounds what one lying neighbour can do: with an honest neighbour beside it, the median of the
    two and silence lies between silence and the honest message, so the liar can at most silence an honest
    neighbour, never make an owner hear more than it would from that neighbour alone.

    Args:
      messages: (..., n_agents, size) what each owner sent.
      graph: (n_agents, n_agents) 1 where receiver ``i`` listens to sender ``j``.
      arrived: (..., n_agents, n_agents) bool, whether sender ``j``'s message reached receiver ``i``.
    Returns:
      (..., n_agents, size + 1).
    """
    listened = (graph > 0) & arrived  # (..., receivers, senders)
    votes = jnp.where(listened[..., None], messages[..., None, :, :], jnp.nan)  # (..., receivers, senders, size)
    silence = jnp.zeros((*votes.shape[:-2], 1, votes.shape[-1]), votes.dtype)
    median = jnp.nanmedian(jnp.concatenate([votes, silence], axis=-2), axis=-2)
    share = jnp.sum(listened, axis=-1) / jnp.maximum(jnp.sum(graph > 0, axis=-1), 1)
    return jnp.concatenate([median, share[..., None].astype(messages.dtype)], axis=-1)


# How an owner combines what its neighbours sent (TrainConfig.message_listening).
LISTENING = {"mean": heard, "median": heard_median}


def draw_delivery(key: jax.Array, channel: MessageChannel, shape: tuple[int, ...]) -> tuple[jax.Array, jax.Array]:
    """Each sender's message age (1, or ``1 + delay`` when late) and whether each message arrives.

    Args:
      key: the draw's key.
      channel: the links' faults.
      shape: the batch shape and the number of agents, ``(..., n_agents)``.
    Returns:
      ``(age (..., n_agents) int32, arrived (..., n_agents, n_agents) bool)``.
    """
    late_key, loss_key = jax.random.split(key)
    late = jax.random.uniform(late_key, shape) < channel.late
    arrived = jax.random.uniform(loss_key, (*shape, shape[-1])) >= channel.loss
    return jnp.where(late, 1 + channel.delay, 1).astype(jnp.int32), arrived


def graph_array(graph: tuple[tuple[float, ...], ...]) -> jax.Array:
    """The communication graph as an array, no owner listening to itself."""
    matrix = np.asarray(graph, np.float32)
    return jnp.asarray(matrix * (1.0 - np.eye(len(matrix), dtype=np.float32)))


__all__ = [
    "ENCODER_HIDDEN",
    "LISTENING",
    "MessageChannel",
    "MessageEncoder",
    "base_over",
    "draw_delivery",
    "graph_array",
    "heard",
    "heard_median",
    "message_readings",
]
