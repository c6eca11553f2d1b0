"""The droop steady state of an islanded case: the operating point the dynamics start from.

Each grid-forming inverter is a balanced EMF ``E_i`` at angle ``delta_i`` behind its filter. In steady state
all of them turn at one frequency ``w`` (per unit) and their controllers sit at their set-points:

* P-f droop:  ``w - 1 = -m_p,i (P_i - P_set,i)``
* Q-V droop with an integrating voltage loop:  ``V_meas,i = V_set,i - m_q,i (Q_i - Q_set,i)``

with ``P_i, Q_i`` the power delivered at the terminal (per unit of the inverter rating), ``V_meas,i`` the mean
of the three terminal phase magnitudes, ``m_p, m_q`` the droops (1 % and 5 % in the paper). Phase angles are
referred to GFM 1. The ``2 n_gfm`` equations in ``E``, ``delta_2..n`` and ``w`` are solved by Newton's method
in float64, the Jacobian taken through the power flow by ``jax.jacrev``.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxmg.grid import powerflow as pf
from jaxmg.grid.case import Case
from jaxmg.grid.devices import grid_forming_params
from jaxmg.grid.network_model import Network


def gfm_terminal_rows(case: Case, network: Network) -> np.ndarray:
    """(n_gfm, 3) indices of each GFM's terminal phases among the network's node-phases."""
    return np.array([[network.info.index(g.node, p) for p in "ABC"] for g in case.gfms])


def emf_phasors(magnitude: jax.Array, angle: jax.Array) -> jax.Array:
    """Balanced EMFs of every GFM, split (2, 3 n_gfm), phases A, B, C of GFM 1 first."""
    shifts = jnp.array([0.0, -2.0 * jnp.pi / 3.0, 2.0 * jnp.pi / 3.0], magnitude.dtype)
    theta = (angle[:, None] + shifts[None, :]).reshape(-1)
    mag = jnp.repeat(magnitude, 3)
    return jnp.stack([mag * jnp.cos(theta), mag * jnp.sin(theta)])


def gfm_terminal_quantities(
    network: Network,
    rating_pu: jax.Array,
    terminal_rows: np.ndarray,
    inputs: pf.PowerFlowInputs,
    solution: pf.PowerFlowSolution,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """P, Q (per unit of each GFM's rating) delivered at the terminal, and V_meas (mean phase magnitude)."""
    current = pf.source_currents(network, inputs, solution).reshape(2, -1, 3)
    voltage = pf.node_voltages(network, inputs, solution)[:, terminal_rows]
    p, q = terminal_power(voltage, current, rating_pu)
    return p, q, jnp.mean(pf.magnitude(voltage), axis=-1)


def terminal_power(voltage: jax.Array, current: jax.Array, rating_pu: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Three-phase P and Q, per unit of each rating, from split phasors (2, n, 3) of V and delivered I."""
    p = jnp.sum(voltage[0] * current[0] + voltage[1] * current[1], axis=-1)
    q = jnp.sum(voltage[1] * current[0] - voltage[0] * current[1], axis=-1)
    # Per-phase per unit is on a third of the base: the three-phase sum over 3 is in units of the base.
    scale = 1.0 / (3.0 * jnp.asarray(rating_pu, p.dtype))
    return p * scale, q * scale


@dataclass(frozen=True)
class IslandedSteadyState:
    inputs: pf.PowerFlowInputs
    solution: pf.PowerFlowSolution
    emf_magnitude: np.ndarray
    emf_angle_rad: np.ndarray
    frequency_pu: float
    p_pu: np.ndarray  # per unit of each GFM's rating
    q_pu: np.ndarray
    v_meas_pu: np.ndarray
    newton_iterations: int
    mismatch: float


def solve_islanded(case: Case, network: Network, *, tol: float = 1e-10, max_newton: int = 30) -> IslandedSteadyState:
    """Droop steady state of an islanded ``case`` (float64 inside; results as float64 NumPy/JAX arrays)."""
    if not case.islanded:
        raise ValueError(f"case {case.name} has a stiff source: it has no droop steady state")
    n = len(case.gfms)
    rows = gfm_terminal_rows(case, network)
    with jax.enable_x64(True):
        gfm = grid_forming_params(case, jnp.float64)
        net = network.astype(jnp.float64)
        base_inputs = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64), pf.nominal_inputs(network))

        def inputs_of(x):
            angle = jnp.concatenate([jnp.zeros(1, x.dtype), x[n : 2 * n - 1]])
            return base_inputs.replace(source=emf_phasors(x[:n], angle))

        def state(x):
            inputs = inputs_of(x)
            solution = pf.solve(net, inputs)
            return (inputs, solution, *gfm_terminal_quantities(net, gfm.rating_pu, rows, inputs, solution))

        def residual(x):
            _, solution, p, q, v = state(x)
            r_p = (x[2 * n - 1] - 1.0) + gfm.m_p * (p - gfm.p_set)
            r_v = v - (gfm.v_set - gfm.m_q * (q - gfm.q_set))
            return jnp.concatenate([r_p, r_v]), solution.converged

        step = jax.jit(lambda x: (residual(x), jax.jacrev(lambda y: residual(y)[0])(x)))
        x = jnp.concatenate([jnp.ones(n), jnp.zeros(n - 1), jnp.ones(1)])
        for iteration in range(1, max_newton + 1):
            (r, converged), jac = step(x)
            if not bool(converged):
                raise RuntimeError(f"{case.name}: power flow diverged in Newton step {iteration}")
            mismatch = float(jnp.max(jnp.abs(r)))
            if mismatch <= tol:
                break
            x = x - jnp.linalg.solve(jac, r)
        else:
            raise RuntimeError(f"{case.name}: droop steady state not found (mismatch {mismatch:.3g})")
        inputs, solution, p, q, v = jax.jit(state)(x)
        unknowns = np.asarray(x)
        return IslandedSteadyState(
            inputs=inputs,
            solution=solution,
            emf_magnitude=unknowns[:n],
            emf_angle_rad=np.concatenate([[0.0], unknowns[n : 2 * n - 1]]),
            frequency_pu=float(unknowns[2 * n - 1]),
            p_pu=np.asarray(p),
            q_pu=np.asarray(q),
            v_meas_pu=np.asarray(v),
            newton_iterations=iteration,
            mismatch=mismatch,
        )


def operating_inputs(case: Case, network: Network) -> pf.PowerFlowInputs:
    """The case's operating point in ``network``'s dtype: its nominal inputs, or its droop steady state."""
    if not case.islanded:
        return pf.nominal_inputs(network)
    dtype = network.branch_from_branch.dtype
    return jax.tree_util.tree_map(lambda x: x.astype(dtype), solve_islanded(case, network).inputs)
