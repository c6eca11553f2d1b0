"""A clairvoyant supervisor: the best open-loop correction sequence for one attack, found by gradient descent
through the grid, to tell what no controller can recover from what the controllers merely miss.

Every controller of the suite corrects each GFM's Vset by at most the agents' authority (``[action]
v_correction_scale_pu``, +-6 %), through the GFMs' set-point limiters, and sees the attack only through its
meters. The oracle keeps the first two limits and drops the third: it knows the whole attack in advance and
chooses all three owners' corrections of the episode together, ``a[t, agent] = tanh(z[t, agent])`` in
[-1, 1] (the action scale), from the control interval in which the attack starts (before it, the grid needs no
correction and the oracle sends none). It minimises :func:`jaxmg.env.recovery.band_excess` of the episode (the
judged observations' excess over 0.8 of the band, and of the frequency band where the family judges the
frequency too) by Adam, through the differentiable dynamics and network solves (:mod:`jaxmg.env.rollout`),
from ``restarts`` starts (the first at zero correction) ``vmap``ped, and keeps the best iterate.

A case the oracle recovers is physically recoverable by a controller with this authority (a causal one may
still miss it: the oracle knows the future). A case it does not recover is, as far as the search can tell,
beyond every controller of the suite; a local search proves nothing, so the report calls such a case
*not recovered by the oracle*, and a case some controller recovers counts as recoverable whatever the oracle
found.

The environment must take absolute actions without the owners' alarm (the oracle's actions are the
corrections) and ``params`` should carry no faults (they would only hide the grid from the oracle).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jaxmg.env.attacks import AttackScenario
from jaxmg.env.environment import EnvParams, MicrogridEnv
from jaxmg.env.recovery import band_excess, judged_steps
from jaxmg.env.rollout import Trajectory, run_episode

# The surrogate aims inside this share of the band, so that its zero meets the exact rule with room to spare.
TARGET_SHARE_OF_BAND = 0.8


class OracleResult(struct.PyTreeNode):
    """The best correction sequence found for one attack."""

    action: jax.Array  # (T, n_agents) in [-1, 1], times the action scale = the correction (pu)
    loss: jax.Array  # () its surrogate: 0 when every judged observation is inside 0.8 of the band(s)
    trajectory: Trajectory  # the episode under those corrections


def episode_loss(
    env: MicrogridEnv,
    params: EnvParams,
    scenario: AttackScenario,
    action: jax.Array,
    frequency_band_pu: float | None = None,
) -> tuple[jax.Array, Trajectory]:
    """The surrogate of the recovery rule for the episode of ``scenario`` under the open-loop ``action`` (T,
    n_agents), and its trajectory; with ``frequency_band_pu`` the GFMs' frequencies are judged too."""

    def replay(obs: jax.Array, step: jax.Array):
        return action[step], step + 1

    trajectory = run_episode(env, params, scenario, replay, jnp.int32(0))
    judged = judged_steps(scenario.first_start_s, env.config.control_interval_s, env.config.episode_steps)
    loss = band_excess(trajectory.voltage / params.v_steady - 1.0, judged, params.band, TARGET_SHARE_OF_BAND)
    if frequency_band_pu is not None:
        loss = loss + band_excess(trajectory.frequency - 1.0, judged, frequency_band_pu, TARGET_SHARE_OF_BAND)
    return loss, trajectory


def best_corrections(
    env: MicrogridEnv,
    params: EnvParams,
    scenario: AttackScenario,
    key: jax.Array,
    *,
    steps: int = 150,
    restarts: int = 2,
    learning_rate: float = 0.1,
    frequency_band_pu: float | None = None,
) -> OracleResult:
    """The oracle for one attack ``scenario`` (module docstring): ``steps`` Adam steps of ``learning_rate`` on
    the pre-tanh corrections from ``restarts`` starts (the first at zero, the others drawn from ``key``).
    ``vmap`` it over cases; ``jit`` it with ``steps``, ``restarts`` and ``frequency_band_pu`` static."""
    if env.config.action_mode != "absolute" or env.config.arming_level > 0:
        raise ValueError(
            "the oracle's actions are the corrections: it needs an absolute-action environment without the "
            f"owners' alarm (got action mode {env.config.action_mode!r}, arming level {env.config.arming_level:g})"
        )
    if steps < 1 or restarts < 1:
        raise ValueError(f"steps and restarts must be positive, got {steps} and {restarts}")
    shape = (env.config.episode_steps, env.n_agents)
    time_end = (jnp.arange(shape[0]) + 1) * env.config.control_interval_s
    allowed = (time_end > scenario.first_start_s)[:, None]  # from the interval the attack starts in

    def corrections(z: jax.Array) -> jax.Array:
        return jnp.where(allowed, jnp.tanh(z), 0.0)

    def loss_of(z: jax.Array) -> jax.Array:
        return episode_loss(env, params, scenario, corrections(z), frequency_band_pu)[0]

    optimiser = optax.adam(learning_rate)
    dtype = params.v_steady.dtype

    def search(z: jax.Array) -> tuple[jax.Array, jax.Array]:
        def body(carry, _):
            z, opt_state, best_z, best_loss = carry
            loss, grad = jax.value_and_grad(loss_of)(z)
            better = loss < best_loss
            best_z = jnp.where(better, z, best_z)
            best_loss = jnp.where(better, loss, best_loss)
            updates, opt_state = optimiser.update(grad, opt_state)
            return (optax.apply_updates(z, updates), opt_state, best_z, best_loss), None

        start = (z, optimiser.init(z), z, jnp.asarray(jnp.inf, dtype))
        (z, _, best_z, best_loss), _ = jax.lax.scan(body, start, None, length=steps)
        final = loss_of(z)  # the last update is judged too
        return jnp.where(final < best_loss, z, best_z), jnp.minimum(final, best_loss)

    starts = jnp.concatenate(
        [jnp.zeros((1, *shape), dtype), 0.5 * jax.random.normal(key, (restarts - 1, *shape), dtype)], axis=0
    )
    best_z, best_loss = jax.vmap(search)(starts)
    winner = jnp.argmin(best_loss)
    action = corrections(best_z[winner])
    loss, trajectory = episode_loss(env, params, scenario, action, frequency_band_pu)
    return OracleResult(action=action, loss=loss, trajectory=trajectory)


__all__ = ["TARGET_SHARE_OF_BAND", "OracleResult", "best_corrections", "episode_loss"]
