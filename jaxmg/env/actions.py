"""What an owner's action means: the correction it sends to its GFM, in units of the full correction.

An action is in [-1, 1]. In the ``absolute`` mode (the paper's) it is the correction; in the ``incremental``
mode it moves the correction the owner holds, ``u_t = clip(u_{t-1} + increment * a, -1, 1)``: an integrator on
the owner's side, so that holding a correction that cancels a persistent offset needs no exact output, and a
small action means a small change. A non-finite action is a failed step that sends no correction, so nothing
non-finite reaches the grid, the observation or the reward.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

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


__all__ = ["ACTION_MODES", "finite_action", "sent_correction"]
