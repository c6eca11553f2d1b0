"""Hand-written reference controllers for :func:`jaxmg.env.run_episode` (no learning).

``integral_controller``: each enabled agent integrates the voltage error of its own GFM bus,
``u <- u + gain (1 - mean(V / V_ss)) / scale``, the textbook secondary voltage control. It shows that
the action space can cancel an attack, and it is the yardstick a learned policy should beat (it needs no
knowledge of the attack, but it reacts only to its own bus).

``consensus_controller``: the distributed secondary voltage control of the literature on islanded
microgrids (distributed-averaging integral control): the same integral of the own bus's error plus a
consensus term that pulls each correction towards its neighbours' over the communication graph of the tie
lines, :func:`microgrid_adjacency`.

``help_request_controller``: the integral controller, and an owner whose correction has reached its limit asks
its neighbours for help with its remaining error, which they integrate beside their own.

:func:`batch_rollouts` rolls one controller family over a grid of gains and a batch of attacks in one
``vmap`` (the gains are traced, so a whole grid is one compiled program); the tuning that scores it with
the project's recovery rule is ``python -m evaluate.tune_baselines``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import jax
import jax.numpy as jnp
import numpy as np

from jaxmg.env.actions import consensus_update, gfm_bus_error
from jaxmg.env.arming import alarm
from jaxmg.env.attacks import AttackScenario
from jaxmg.env.environment import EnvParams, MicrogridEnv
from jaxmg.env.rollout import Trajectory, run_episode
from jaxmg.errors import DataError
from jaxmg.grid.case import Case
from jaxmg.grid.network import build_network

PolicyCarry = TypeVar("PolicyCarry")
# ``policy(obs, carry) -> (action, carry)``: the carry is whatever state the controller keeps between steps
# (a pytree of arrays), one type per controller; a bare ``Policy`` is ``Policy[Any]``.
Policy = Callable[[jax.Array, PolicyCarry], tuple[jax.Array, PolicyCarry]]
Carry = tuple[jax.Array, jax.Array, jax.Array]  # corrections (action units), alarm latch, alarm filter


def no_control(env: MicrogridEnv) -> tuple[Policy[jax.Array], jax.Array]:
    """The nominal grid: every correction zero."""

    def policy(obs: jax.Array, carry: jax.Array):
        return jnp.zeros(env.n_agents, obs.dtype), carry

    return policy, jnp.zeros(())


def plain_policy(act: Callable[[jax.Array], jax.Array]) -> tuple[Policy[jax.Array], jax.Array]:
    """A memoryless controller from a plain function of the observations, e.g. a third-party learner's policy.

    Args:
        act: ``(n_agents, observation_size) -> (n_agents,)`` corrections in [-1, 1], traceable by ``jit``.

    Returns:
        ``(policy, carry)`` for :func:`jaxmg.env.run_episode`.
    """

    def policy(obs: jax.Array, carry: jax.Array):
        return jnp.reshape(act(obs), (obs.shape[0],)).astype(obs.dtype), carry

    return policy, jnp.zeros(())


def integral_controller(
    env: MicrogridEnv, params: EnvParams, *, gain: float = 0.8, agents: tuple[int, ...] | None = None
) -> tuple[Policy[Carry], Carry]:
    """Integral correction on each agent in ``agents`` (all by default); returns (policy, initial carry: the
    corrections and the owners' alarm latch, :mod:`jaxmg.env.arming`)."""
    dtype = params.v_steady.dtype
    chosen = jnp.array(agents if agents is not None else range(env.n_agents))
    enabled = jnp.zeros(env.n_agents, dtype).at[chosen].set(1.0)
    gfm_bus = env.gfm_observation_slice

    def policy(obs: jax.Array, carry: Carry):
        correction, on = _arm(env, obs, carry)
        error = gfm_bus_error(obs[:, gfm_bus])
        correction = jnp.clip(correction + enabled * gain * error / params.v_correction_scale, -1.0, 1.0)
        return _silenced(correction, on)

    return policy, _initial_carry(env, dtype)


def _initial_carry(env: MicrogridEnv, dtype: jnp.dtype) -> Carry:
    """A reference controller's carry: its corrections and its owners' alarm (:mod:`jaxmg.env.arming`)."""
    latch = jnp.full(env.n_agents, env.config.arming_level <= 0)
    return jnp.zeros(env.n_agents, dtype), latch, jnp.zeros((env.n_agents, env.max_inverters_per_agent), dtype)


def _arm(env: MicrogridEnv, obs: jax.Array, carry: Carry) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    """The carry's corrections and the alarm after this observation's newest reading: the environment silences
    an owner whose alarm has not fired, so the controller's integrator must not run meanwhile."""
    correction, was_armed, filtered = carry
    newest = obs[:, : env.observed_phases_per_agent].reshape(env.n_agents, env.max_inverters_per_agent, -1)
    return correction, alarm(was_armed, filtered, newest, env.config.arming_level, env.config.arming_alpha)


def _silenced(correction: jax.Array, on: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, Carry]:
    latch, filtered = on
    correction = jnp.where(latch, correction, 0.0)
    return correction, (correction, latch, filtered)


def microgrid_of_node(case: Case) -> dict[str, int]:
    """Microgrid number of every energized node: the islands left when the case's tie switches open, each
    named by the microgrid of the GFM inside it (the partition :func:`jaxmg.grid.network.build_network`
    computes and checks: one GFM per island, no node in none, every inverter in its own microgrid)."""
    return dict(build_network(case).info.microgrid_of_node)


def tie_adjacency(
    tie_ends: tuple[tuple[str, str], ...], membership: dict[str, int], microgrids: tuple[int, ...]
) -> np.ndarray:
    """(n, n) symmetric 0/1 adjacency between ``microgrids`` (in that order): ``i ~ j`` when a tie switch
    with ends ``(a, b)`` has node ``a`` in one and node ``b`` in the other. Pure; no self-loops."""
    position = {mg: k for k, mg in enumerate(microgrids)}
    adjacency = np.zeros((len(microgrids), len(microgrids)))
    for a, b in tie_ends:
        i, j = membership.get(a), membership.get(b)
        if i is None or j is None or i == j or i not in position or j not in position:
            continue  # a tie inside one microgrid, or to a part without an agent, carries no message
        adjacency[position[i], position[j]] = adjacency[position[j], position[i]] = 1.0
    return adjacency


def microgrid_adjacency(case: Case, env: MicrogridEnv) -> np.ndarray:
    """(n_agents, n_agents) communication graph of the agents: two agents talk when a tie switch of
    ``case.toml`` (``[microgrids] tie_switches``) joins their microgrids. Agent ``a``'s microgrid is its
    GFM's, and a tie's microgrids are those of its two nodes in :func:`microgrid_of_node`."""
    if not case.tie_switches:
        raise DataError(case.folder / "case.toml", None, "microgrids.tie_switches", None, "none: no graph")
    microgrids = tuple(case.gfms[g].microgrid for g in env.agent_gfm_index)
    return tie_adjacency(case.tie_ends, microgrid_of_node(case), microgrids)


def consensus_controller(
    env: MicrogridEnv,
    params: EnvParams,
    adjacency: np.ndarray | jax.Array,
    *,
    error_gain: float | jax.Array,
    consensus_gain: float | jax.Array,
) -> tuple[Policy[Carry], Carry]:
    """Distributed consensus secondary voltage control; returns (policy, initial carry: the corrections and
    the owners' alarm latch).

    Each agent ``i`` integrates its own GFM bus's voltage error and the disagreement with its neighbours'
    corrections over the tie lines' communication graph ``a_ij`` (:func:`microgrid_adjacency`)::

        u_i <- clip(u_i + error_gain (1 - mean V_i / V_ss,i) / scale + consensus_gain sum_j a_ij (u_j - u_i), -1, 1)

    in action units (``scale = params.v_correction_scale``); ``consensus_gain = 0`` is
    :func:`integral_controller` with ``gain = error_gain``, bit for bit. The neighbours' corrections are the
    ones they applied at the previous step (what a secondary-control link carries); the policy keeps them
    in its carry, the observation needs nothing more.

    Why consensus helps: with a local integral alone, each GFM must cancel its own attack by itself, within
    its own ``+-scale`` authority, and it trusts only its own sensor. With the consensus term, (1) an
    attacked GFM's neighbours share the correction burden: their corrections are pulled towards the
    attacked one's, so they push voltage into the tie lines from their side and the attacked microgrid
    needs less authority of its own (its neighbours take part of the correction the local integral would
    leave to it alone); (2) a microgrid whose own
    sensor is spoofed (or whose controller is fed a false error) is pulled back by its neighbours, whose
    corrections do not follow the false error. With local integrals alone, the spoofed owner winds its
    correction to the limit and its neighbours wind theirs the other way to hold their own buses (a
    circulating reactive flow through the ties that only the action limit stops); with consensus the
    corrections settle, small, and the spoofed microgrid stays where its neighbours hold it.
    The price is the classical one of distributed averaging: at equilibrium ``error_gain e / scale =
    consensus_gain L u`` (``L`` the graph Laplacian), so only the errors' sum is driven to zero, not each
    one; a single attacked GFM keeps a residual error of roughly ``(consensus_gain / error_gain) (L d)_i``
    for an attack ``d``. The gains are tuned (``python -m evaluate.tune_baselines``) so that this residual
    stays inside the band.

    The gains may be traced (a ``vmap`` over a grid of them, :func:`batch_rollouts`).
    """
    dtype = params.v_steady.dtype
    a = jnp.asarray(adjacency, dtype)
    if a.shape != (env.n_agents, env.n_agents):
        raise ValueError(f"adjacency must be ({env.n_agents}, {env.n_agents}), got {a.shape}")
    enabled = jnp.ones(env.n_agents, dtype)
    gfm_bus = env.gfm_observation_slice

    def policy(obs: jax.Array, carry: Carry):
        correction, on = _arm(env, obs, carry)
        error = gfm_bus_error(obs[:, gfm_bus])
        scale = params.v_correction_scale
        return _silenced(consensus_update(correction, error, a, enabled * error_gain, consensus_gain, scale), on)

    return policy, _initial_carry(env, dtype)


def help_request_controller(
    env: MicrogridEnv,
    params: EnvParams,
    adjacency: np.ndarray | jax.Array,
    *,
    error_gain: float = 0.8,
    help_gain: float = 0.4,
    saturation: float = 0.999,
) -> tuple[Policy[tuple[Carry, jax.Array]], tuple[Carry, jax.Array]]:
    """Secondary voltage control in which an owner out of authority asks its neighbours for help; returns
    (policy, initial carry: the integral controller's carry and the requests sent last).

    Each owner ``i`` integrates its own GFM bus's error and the help requests ``r_j`` its neighbours sent at
    the previous step over the tie lines' graph ``a_ij`` (:func:`microgrid_adjacency`)::

        u_i <- clip(u_i + error_gain e_i / scale + help_gain sum_j a_ij r_j / scale, -1, 1)
        r_i = e_i if |u_i| >= saturation else 0

    An owner asks only while its correction is at its limit, so until one does this is
    :func:`integral_controller`: every owner drives its own error to zero, and what the consensus term of
    :func:`consensus_controller` costs (its equilibrium ``error_gain e / scale = consensus_gain L u`` leaves
    errors wherever the owners need different corrections, as when every GFM is attacked) is not paid. An
    owner at its limit keeps an error; its neighbours then settle where ``error_gain e_i = -help_gain sum_j
    a_ij r_j``: they accept an error of their own, pushing voltage into the ties, in proportion to the help
    asked. A request is an error reading, sent only while its owner cannot answer it itself.

    Args:
        env: the absolute-action environment it runs in (its alarm silences an owner as it does the others).
        params: its params (the correction's scale).
        adjacency: (n_agents, n_agents) ``a_ij``, receiver ``i``, sender ``j``.
        error_gain: ``k``, per unit of the own GFM bus's voltage error, in units of the scale.
        help_gain: per unit of a neighbour's request, in units of the scale.
        saturation: the share of the correction's range at which an owner asks.
    """
    dtype = params.v_steady.dtype
    a = jnp.asarray(adjacency, dtype)
    if a.shape != (env.n_agents, env.n_agents):
        raise ValueError(f"adjacency must be ({env.n_agents}, {env.n_agents}), got {a.shape}")
    gfm_bus = env.gfm_observation_slice

    def policy(obs: jax.Array, carry: tuple[Carry, jax.Array]):
        own, requests = carry
        correction, on = _arm(env, obs, own)
        error = gfm_bus_error(obs[:, gfm_bus])
        scale = params.v_correction_scale
        moved = jnp.clip(correction + error_gain * error / scale + help_gain * (a @ requests) / scale, -1.0, 1.0)
        correction, own = _silenced(moved, on)
        asked = jnp.where(jnp.abs(correction) >= saturation, error, 0.0).astype(dtype)
        return correction, (own, asked)

    return policy, (_initial_carry(env, dtype), jnp.zeros(env.n_agents, dtype))


def batch_rollouts(
    env: MicrogridEnv,
    params: EnvParams,
    make_policy: Callable[[jax.Array], tuple[Policy[Any], Any]],
    gains: jax.Array,
    scenarios: AttackScenario,
) -> Trajectory:
    """Every row of ``gains`` (G, k) against every attack of ``scenarios`` (C,): ``make_policy(row) ->
    (policy, carry)`` builds the controller; ``jax.vmap(run_episode)`` over both, one ``jit``. The
    trajectory's fields have leading axes (G, C, T)."""

    def one(row: jax.Array, scenario: AttackScenario) -> Trajectory:
        policy, carry = make_policy(row)
        return run_episode(env, params, scenario, policy, carry)

    over_cases = jax.vmap(one, in_axes=(None, 0))
    return jax.jit(jax.vmap(over_cases, in_axes=(0, None)))(jnp.asarray(gains, params.v_steady.dtype), scenarios)


__all__ = [
    "Policy",
    "batch_rollouts",
    "consensus_controller",
    "help_request_controller",
    "integral_controller",
    "microgrid_adjacency",
    "microgrid_of_node",
    "no_control",
    "plain_policy",
    "tie_adjacency",
]
