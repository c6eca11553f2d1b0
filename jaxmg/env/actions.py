"""What an owner's action means: the correction it sends to its GFM, in units of the full correction.

An action is in [-1, 1]. In the ``absolute`` mode (the paper's) it is the correction; in the ``incremental``
mode it moves the correction the owner holds, ``u_t = clip(u_{t-1} + increment * a, -1, 1)``: an integrator on
the owner's side, so that holding a correction that cancels a persistent offset needs no exact output, and a
small action means a small change. A non-finite action is a failed step that sends no correction, so nothing
non-finite reaches the grid, the observation or the reward.

Under the incremental mode an owner may also run a consensus base controller (:class:`ConsensusBase`): the
distributed secondary voltage control of :func:`jaxmg.env.controllers.consensus_controller`, whose step
(:func:`consensus_update`) moves the held correction before the owner's own increment does. The learned action
is then a residual on a controller that already shares an attacked neighbour's burden, which a policy trained
on its own microgrid's reward does not learn to do by itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

import jax
import jax.numpy as jnp
import numpy as np

from jaxmg.env.link import MAX_CORRECTION_DELAY

Array = TypeVar("Array", jax.Array, np.ndarray)  # the consensus step's arrays: all JAX or all NumPy

# "absolute": the action is the correction (the paper's); "incremental": the action moves the correction.
ACTION_MODES = ("absolute", "incremental")


def finite_action(action: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(whether every entry of ``action`` is finite, the action clipped to [-1, 1] with a non-finite entry as 0).

    Args:
        action: (n_agents,) the actions the policy chose.
    Returns:
        A scalar bool and an array shaped like ``action``.
    """
    valid = jnp.all(jnp.isfinite(action))
    return valid, jnp.where(jnp.isfinite(action), jnp.clip(action, -1.0, 1.0), 0.0)


def sent_correction(previous: jax.Array, action: jax.Array, mode: str, increment: float) -> jax.Array:
    """The correction each owner sends, in action units.

    Args:
        previous: (n_agents,) the correction each owner sent last.
        action: (n_agents,) a :func:`finite_action`.
        mode: one of :data:`ACTION_MODES` (static).
        increment: in the incremental mode, the largest change of the correction per step, share of full scale.
    Returns:
        (n_agents,) in [-1, 1].
    """
    if mode == "incremental":
        return jnp.clip(previous + increment * action, -1.0, 1.0)
    return action


@dataclass(frozen=True)
class ConsensusBase:
    """The owners' consensus base controller (static: a ``jit`` constant).

    ``adjacency[i][j]`` is 1 when owner ``i`` reads owner ``j``'s last correction over the secondary-control
    link (the case's tie-line graph, :func:`jaxmg.env.controllers.microgrid_adjacency`), as the consensus
    controller does. That link fails as the messages' links do (:class:`jaxmg.rl.messages.MessageChannel`): a
    correction is lost with ``loss`` (per receiver and sender, every interval; a lost one drops out of the
    receiver's consensus term for that interval), and a sender's corrections are heard ``delay`` intervals older
    with ``late`` (per sender, every interval). All 0: a perfect link. A receiver knows which corrections came
    late (each is stamped with its interval) and couples to those at ``late_share`` of ``consensus_gain``: on a
    late link the full coupling makes the owners' corrections swing (docs/training.md, why a late neighbour
    link costs the base so much). With ``hold_lost`` a receiver that loses a correction holds the last one it
    heard from that sender (``jaxmg.env.link.LinkState.heard``) in place of dropping the sender from its term;
    a held correction is at least an interval old, so it is coupled at ``late_share`` too.

    With a ``readback_gain`` above 0 an owner integrates its error at that gain while its GFM reads back a correction
    other than the one the owner sent last, which a late or lossy set-point link shows at once: a delayed loop
    needs a smaller gain than a prompt one (docs/gridlabd.md, ``z^2 - z + g b = 0``), so ``error_gain`` can be
    the prompt loop's.

    With ``dead_band`` the owner's learned increment acts only while its reading of its GFM bus's error is
    larger than it (:func:`residual_increment`): inside it the base alone moves the correction, so a resting
    point inside it is the base's own equilibrium, whatever the policy makes of its other readings.
    """

    error_gain: float  # k: per unit of the own GFM bus's voltage error, in units of the scale
    consensus_gain: float  # c: per unit of disagreement with a neighbour's correction
    adjacency: tuple[tuple[float, ...], ...]
    loss: float = 0.0  # probability that a neighbour's correction does not arrive
    late: float = 0.0  # probability that a sender's correction is heard ``delay`` intervals older
    delay: int = 1  # intervals, at most jaxmg.env.link.MAX_CORRECTION_DELAY
    late_share: float = 1.0  # share of consensus_gain for a correction heard late (its interval stamp tells)
    hold_lost: bool = False  # a lost correction: hold the sender's last one heard (False: drop it from the term)
    dead_band: float = 0.0  # pu of V / V_ss: the learned increment is 0 while |GFM-bus error read| <= it
    # the error gain while an owner's GFM reads back another correction than the one it sent last (its own
    # set-point link is late or lost one); 0: error_gain always
    readback_gain: float = 0.0

    def __post_init__(self) -> None:
        for name, ok in (
            ("loss", 0.0 <= self.loss <= 1.0),
            ("late", 0.0 <= self.late <= 1.0),
            ("delay", 1 <= self.delay <= MAX_CORRECTION_DELAY),
            ("late_share", 0.0 <= self.late_share <= 1.0),
            ("dead_band", 0.0 <= self.dead_band < 1.0),
            ("readback_gain", self.readback_gain >= 0.0),
        ):
            if not ok:
                raise ValueError(f"ConsensusBase.{name} = {getattr(self, name)!r} is out of range")

    @property
    def faulty(self) -> bool:
        """Whether its link loses or delays corrections (the environment then draws its faults)."""
        return self.loss > 0 or self.late > 0


def gfm_bus_error(gfm_phases):
    """(...,) an owner's voltage error at its GFM bus from its readings of the bus's phases (..., 3), V / V_ss:
    1 less their mean. The error the integral and consensus controllers integrate, the consensus base in the
    environment and the integral owner's federate on GridLAB-D alike. NumPy in, NumPy out (the federate's own
    precision); a JAX array (traced or not) in, a JAX array out."""
    return 1.0 - gfm_phases.mean(axis=-1)


def residual_increment(action: Array, error: Array, dead_band: float) -> Array:
    """The learned actions that move the corrections over a consensus base with a dead band: each owner's
    action where its GFM-bus error read is outside ``dead_band``, 0 inside it (:attr:`ConsensusBase.dead_band`).
    NumPy in, NumPy out (an owner's federate on GridLAB-D); JAX in, JAX out.

    Args:
        action: (n_agents,) finite actions in [-1, 1].
        error: (n_agents,) each owner's :func:`gfm_bus_error` of the readings the action was chosen from.
        dead_band: pu of V / V_ss; 0 passes every action.
    Returns:
        (n_agents,) shaped and typed like ``action``.
    """
    if dead_band <= 0:
        return action
    outside = abs(error) > dead_band
    return action * outside.astype(action.dtype)


def consensus_update(
    correction: Array,
    error: Array,
    adjacency: Array,
    error_gain: float | Array,
    consensus_gain: float | Array,
    scale: float | Array,
    neighbours: Array | None = None,
) -> Array:
    """One step of distributed-averaging secondary voltage control, in action units::

        u_i <- clip(u_i + error_gain e_i / scale + consensus_gain sum_j a_ij (u_j - u_i), -1, 1)

    The environment's consensus base, the consensus controller and an owner's federate on GridLAB-D alike:
    NumPy arrays in, NumPy out (the federate's own precision); JAX arrays (traced or not) in, JAX out.

    Args:
        correction: (n_agents,) each owner's correction ``u`` at the previous step.
        error: (n_agents,) ``1 - mean V / V_ss`` of each owner's GFM bus, as its meter reads it.
        adjacency: (n_agents, n_agents) ``a_ij``, receiver ``i``, sender ``j``; the diagonal is ignored.
        error_gain: (n_agents,) the gain ``k`` of each owner (may be traced).
        consensus_gain: the gain ``c`` (may be traced).
        scale: pu of set-point per unit of correction.
        neighbours: (n_agents,) each sender's correction as its receivers hear it, or (n_agents, n_agents) as
            each receiver ``i`` hears sender ``j``'s (None: ``correction``, a perfect link); a lost one is a zero
            of ``adjacency``.
    Returns:
        (n_agents,) in [-1, 1].
    """
    heard = correction if neighbours is None else neighbours
    if heard.ndim == 2:  # nobody hears itself: a receiver's own entry counts as its own correction
        heard_sum = (adjacency * heard).sum(axis=1) - adjacency.diagonal() * (heard.diagonal() - correction)
    else:
        heard_sum = adjacency @ heard
    disagreement = heard_sum - adjacency.sum(axis=1) * correction  # sum_j a_ij (u_j - u_i)
    return (correction + error_gain * error / scale + consensus_gain * disagreement).clip(-1.0, 1.0)


__all__ = [
    "ACTION_MODES",
    "ConsensusBase",
    "consensus_update",
    "finite_action",
    "residual_increment",
    "sent_correction",
]
