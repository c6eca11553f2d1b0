"""Three-phase unbalanced power flow on a :class:`~jaxmg.grid.network_model.Network`, ``jit``/``vmap``/``grad``-able.

The unknowns are the voltages across the non-linear branches (constant-power and constant-current loads,
grid-following inverters); everything linear is already folded into the network's maps. The solve is the
Z-bus fixed point ``U = branch_from_source @ s + branch_from_branch @ I(U)``, started from the no-load
voltages or from a previous solution (warm start). Gradients come from the implicit function theorem
(:mod:`jaxmg.grid.fixed_point`), so they are exact at the converged solution and cheap.

Non-convergence is never a silent NaN: :class:`PowerFlowSolution` carries ``converged``, ``iterations``
and ``residual``; a diverging solve reports ``converged == False`` (and a NaN or large residual).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
from flax import struct

from jaxmg.grid.fixed_point import solve_fixed_point
from jaxmg.grid.network_model import LoadBands, Network

DEFAULT_MAX_ITER = 50


class PowerFlowInputs(struct.PyTreeNode):
    """What may change between solves (and be batched with ``vmap``)."""

    source: jax.Array  # (2, n_src): stiff-source phase voltages, or GFM internal EMF phasors, per unit
    load_scale: jax.Array  # (): multiplies every load of the case (on top of the case's own scale)
    gfl_power: jax.Array  # (2, n_gfl): GFL injected P + jQ, three-phase, per unit of the kVA base


class PowerFlowSolution(struct.PyTreeNode):
    branch_voltage: jax.Array  # (2, n_b): voltage across each non-linear branch, per unit
    iterations: jax.Array
    residual: jax.Array  # max |change| of branch voltage at the last iteration, per unit
    converged: jax.Array  # bool


def nominal_inputs(network: Network) -> PowerFlowInputs:
    """The case's own operating point: nominal sources, load scale 1, GFL set-points from the data."""
    dtype = network.nominal_source.dtype
    return PowerFlowInputs(
        source=network.nominal_source,
        load_scale=jnp.ones((), dtype),
        gfl_power=network.nominal_gfl_power,
    )


def default_tolerance(dtype: jnp.dtype) -> float:
    """Per-unit convergence tolerance a solve in ``dtype`` can reach reliably."""
    return 1e-10 if jnp.dtype(dtype) == jnp.float64 else 2e-6


def apply_block(block: jax.Array, vector: jax.Array) -> jax.Array:
    """A real-split complex matrix (2m, 2n) times a split vector (2, n) -> (2, m)."""
    return (block @ vector.reshape(-1)).reshape(2, -1)


def branch_consumption(network: Network, inputs: PowerFlowInputs) -> jax.Array:
    """Power each branch consumes at nominal voltage, per-phase per unit; inverters consume negative power."""
    loads = network.load_s_nominal * inputs.load_scale
    inverters = -jnp.repeat(inputs.gfl_power, 3, axis=-1)  # each phase carries a third: same per-unit value
    return jnp.concatenate([loads, inverters], axis=-1)


def branch_injection(network: Network, inputs: PowerFlowInputs, branch_voltage: jax.Array) -> jax.Array:
    """Current injected into the network by each branch at the given branch voltages (2, n_b)."""
    s = branch_consumption(network, inputs)
    if network.load_bands is not None:
        return _banded_injection(network, network.load_bands, s, branch_voltage)
    u_re, u_im = branch_voltage
    magnitude_sq = u_re**2 + u_im**2
    magnitude = jnp.sqrt(magnitude_sq)
    # conj(S) * U / |U|^2 is the constant-power current; conj(S) * U / (|U| V_nom) the constant-current one.
    scale = jnp.where(network.branch_is_current > 0, 1.0 / (magnitude * network.branch_v_nominal), 1.0 / magnitude_sq)
    conj_s_times_u_re = s[0] * u_re + s[1] * u_im
    conj_s_times_u_im = s[0] * u_im - s[1] * u_re
    return -jnp.stack([conj_s_times_u_re, conj_s_times_u_im]) * scale


def _banded_injection(network: Network, bands: LoadBands, s: jax.Array, branch_voltage: jax.Array) -> jax.Array:
    """:func:`branch_injection` with OpenDSS's voltage bands: the consumed current is
    ``(P f_p - j Q f_q) u / v_nominal`` with ``u`` the unit phasor of the branch voltage and real factors
    ``f`` of ``x = |U| / v_nominal`` that depend on the band ``x`` is in (see :class:`LoadBands`)."""
    u_re, u_im = branch_voltage
    magnitude = jnp.sqrt(u_re**2 + u_im**2)
    v_nominal = network.branch_v_nominal
    x = magnitude / v_nominal
    is_current = network.branch_is_current > 0
    # High band exponent: constant impedance matched at v_max, from a power (x^2) or a current (x) law.
    high = x / jnp.where(is_current, bands.v_max, bands.v_max**2)
    low = bands.v_low + bands.low_slope * (x - bands.v_low)

    def factor(exponent: jax.Array) -> jax.Array:
        nominal = jnp.where(is_current, 1.0, x ** (exponent - 1.0))
        in_band = jnp.where(x > bands.v_max, high, nominal)
        return jnp.where(x <= bands.v_low, x, jnp.where(x <= bands.v_min, low, in_band))

    f_p, f_q = factor(bands.p_exponent), factor(bands.q_exponent)
    g_re = s[0] * f_p / v_nominal
    g_im = -s[1] * f_q / v_nominal
    unit_re, unit_im = u_re / magnitude, u_im / magnitude
    return -jnp.stack([g_re * unit_re - g_im * unit_im, g_re * unit_im + g_im * unit_re])


def no_load_branch_voltage(network: Network, inputs: PowerFlowInputs) -> jax.Array:
    return apply_block(network.branch_from_source, inputs.source)


def fixed_point_map(branch_voltage: jax.Array, theta: tuple[Network, PowerFlowInputs]) -> jax.Array:
    """The Z-bus map ``U -> U_0(s) + Z I(U)`` whose fixed point is the solution."""
    network, inputs = theta
    return _map_with_no_load(branch_voltage, (network, inputs, no_load_branch_voltage(network, inputs)))


def _map_with_no_load(branch_voltage: jax.Array, theta: tuple[Network, PowerFlowInputs, jax.Array]) -> jax.Array:
    # The no-load voltages are computed once per solve, outside the iteration.
    network, inputs, no_load = theta
    return no_load + apply_block(network.branch_from_branch, branch_injection(network, inputs, branch_voltage))


def solve(
    network: Network,
    inputs: PowerFlowInputs,
    init: jax.Array | None = None,
    *,
    tol: float | None = None,
    max_iter: int = DEFAULT_MAX_ITER,
) -> PowerFlowSolution:
    """Solve the power flow for one operating point (``vmap`` it for batches).

    ``init`` is a previous solution's ``branch_voltage`` (warm start); by default the no-load voltages.
    """
    dtype = network.branch_from_branch.dtype
    chex.assert_shape(inputs.source, (2, network.n_sources))
    chex.assert_shape(inputs.gfl_power, (2, network.n_gfl))
    chex.assert_type([inputs.source, inputs.gfl_power], dtype)
    tol = default_tolerance(dtype) if tol is None else tol
    no_load = no_load_branch_voltage(network, inputs)
    x0 = no_load if init is None else init
    chex.assert_shape(x0, (2, network.n_branches))
    acceleration = network.info.fixed_point_acceleration
    result = solve_fixed_point(_map_with_no_load, (network, inputs, no_load), x0, tol, max_iter, acceleration)
    converged = (result.residual <= tol) & jnp.all(jnp.isfinite(result.value))
    return PowerFlowSolution(result.value, result.iterations, result.residual, converged)


def node_voltages(network: Network, inputs: PowerFlowInputs, solution: PowerFlowSolution) -> jax.Array:
    """Every node-phase voltage (2, N), in the order of ``network.info.node_phases``."""
    injection = branch_injection(network, inputs, solution.branch_voltage)
    return apply_block(network.node_from_source, inputs.source) + apply_block(network.node_from_branch, injection)


def source_currents(network: Network, inputs: PowerFlowInputs, solution: PowerFlowSolution) -> jax.Array:
    """Current each source terminal injects into the network (2, n_src), per unit."""
    injection = branch_injection(network, inputs, solution.branch_voltage)
    return apply_block(network.source_current_from_source, inputs.source) + apply_block(
        network.source_current_from_branch, injection
    )


def magnitude(phasors: jax.Array) -> jax.Array:
    """|V| of split phasors (2, ...) -> (...)."""
    return jnp.sqrt(phasors[0] ** 2 + phasors[1] ** 2)


__all__ = [
    "PowerFlowInputs",
    "PowerFlowSolution",
    "apply_block",
    "branch_injection",
    "fixed_point_map",
    "magnitude",
    "node_voltages",
    "nominal_inputs",
    "solve",
    "source_currents",
]
