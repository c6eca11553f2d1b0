"""Inverter dynamics on the phasor network: one integration step = network solve + device state update.

Grid-forming inverter ``i`` (GridLAB-D ``inverter_dyn``, GRID_FORMING, PSET_MODE; per unit of its rating):

* a balanced EMF ``E_i`` at angle ``theta_i`` behind its filter ``Rf + jXf`` (a Norton source in the network);
* measurement filters ``t_p p' = P - p``, ``t_q q' = Q - q``, ``t_v v' = V_s - v``, where ``P, Q`` are the
  power delivered at the terminal, ``V`` the mean of its three terminal phase magnitudes and
  ``V_s = V + (k_s - 1)(V - V_0)`` its voltage sensor's reading, of gain ``k_s`` about the case's operating
  point ``V_0`` (``k_s = 1``, the data's value: it reads its terminal; a calibration to an engine whose GFM
  regulates a reading that moves less than its bus fits ``k_s < 1``);
* P-f droop ``w_i = 1 + m_p (P_set - p)`` (per unit) and ``theta_i' = w_base (w_i - 1)``;
* Q-V droop ``V_ref = V_set - m_q (q - Q_set)`` and a PI loop ``E = clip(xi + k_pv e, E_min, E_max)``,
  ``xi' = k_iv e`` with ``e = V_ref - v`` (the integrator stops while ``E`` is saturated in ``e``'s direction);
* the set-points of the paper's eqs. (3)-(5), ``V_set = V_nom + V_res + V_attack`` (likewise ``P_set``), pass
  through a limiter (``v_set_min/max``, ``p_set_min/max`` in ``gfm.csv``) before the droops see them.

Grid-following inverter ``j`` (GFL_CURRENT_SOURCE-like): a balanced current source aligned with each phase's
terminal voltage (an ideal PLL). Its per-phase current ``i_j`` (d + jq, per unit) tracks the current that
delivers its set-point at the measured voltage (the mean of its phase magnitudes),
``t_c i_j' = S_set,j / V_j - i_j``, so in steady state it injects exactly ``S_set`` in total, shared over
the phases in proportion to their voltage magnitudes, and during transients it lags by ``t_c``. In the
network it is a constant-current branch.

Integration: the state is stiff (10 ms filters, a ~10 Hz angle-power mode at -50 +- 67j /s, GFL loops at
-50 /s) next to the slow voltage loop (-6.3 /s), so it is integrated by the linearly implicit trapezoidal
rule ``x_{n+1} = x_n + dt (I - dt/2 J)^-1 f(x_n)`` (the one-stage Rosenbrock method with gamma = 1/2), with
``J`` the Jacobian of the state derivative at the steady state, taken once through the network solution.
For linear dynamics it is the trapezoidal rule (A-stable, second order); the attacks keep the grid in a
mildly non-linear regime, where the frozen Jacobian costs little accuracy: ``tests/test_dynamics.py`` checks
the step against half the step and against Heun's method at 1 ms (no Jacobian involved); the measured
differences are in ``docs/results.md``. Each step costs one network solve, warm-started from a first-order
prediction; every solve's convergence is tracked and reported, never hidden.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import cast

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.flatten_util import ravel_pytree

from jaxmg.grid import powerflow as pf
from jaxmg.grid.case import Case
from jaxmg.grid.devices import GridFollowingParams, GridFormingParams, grid_following_params, grid_forming_params
from jaxmg.grid.network import build_network
from jaxmg.grid.network_model import Network, filter_impedance_pu
from jaxmg.grid.steady_state import IslandedSteadyState, emf_phasors, solve_islanded, terminal_power

# A solve stops when an iteration moves no branch voltage by more than this. The Z-bus map's Jacobian has
# max-norm 0.28 at the steady state (spectral radius 0.046), so the voltages are then within
# 0.28 / (1 - 0.28) * tol = 1e-5 pu of the fixed point, a tenth of the 1e-4 pu the
# observations need; the predicted warm start meets it in one iteration unless the set-points jump.
DEFAULT_SOLVE_TOL = 2.5e-5


class DeviceState(struct.PyTreeNode):
    """The dynamic state of every inverter."""

    angle: jax.Array  # (n_gfm,) EMF angle, rad, in a frame turning at the nominal frequency
    v_integral: jax.Array  # (n_gfm,) voltage-PI integrator (the EMF magnitude when k_pv = 0)
    p_meas: jax.Array  # (n_gfm,) filtered P, per unit of rating
    q_meas: jax.Array  # (n_gfm,) filtered Q
    v_meas: jax.Array  # (n_gfm,) filtered mean terminal magnitude, per unit
    gfl_current: jax.Array  # (2, n_gfl) per-phase d + jq current of each GFL, per unit


class SetPoints(struct.PyTreeNode):
    """The time-varying inputs of an integration step: the GFMs' total set-points (nominal + correction +
    attack, before the limiter), and the operating conditions the devices do not control.

    ``load_scale`` multiplies the case's constant-power and constant-current loads (``PowerFlowInputs.
    load_scale``; the constant-impedance loads are folded into the network's admittances and stay as they
    are) and ``gfl_scale`` each GFL's ``S_set`` (P and Q alike: a change of its primary resource or dispatch).
    ``None`` (the default) is the case's own value, 1, and skips the scaling, so every caller that gives
    only ``v_set``/``p_set`` gets the numbers of an unscaled model to the bit (and an explicit 1 does too:
    ``x * 1.0 == x``).
    """

    v_set: jax.Array  # (n_gfm,) per unit
    p_set: jax.Array  # (n_gfm,) per unit of rating
    load_scale: jax.Array | None = None  # () load level, 1 = the case's
    gfl_scale: jax.Array | None = None  # (n_gfl,) multiplies each GFL's S_set, 1 = its set-point


class Outputs(struct.PyTreeNode):
    """Algebraic quantities of one network solution."""

    terminal_voltage: jax.Array  # (n_inv, 3) phase magnitudes at every inverter's terminal, inverter order
    p: jax.Array  # (n_gfm,) GFM terminal P, per unit of rating
    q: jax.Array  # (n_gfm,)
    emf: jax.Array  # (n_gfm,) EMF magnitude
    frequency: jax.Array  # (n_gfm,) per unit
    converged: jax.Array  # bool
    iterations: jax.Array  # int32


class WarmStart(struct.PyTreeNode):
    """The last network solution and the inputs it was solved for: the next solve's predictor."""

    branch_voltage: jax.Array  # (2, n_b)
    inputs: jax.Array  # stacked source phasors and GFL currents


@dataclass(frozen=True)
class ModelInfo:
    """Static description of a model (not traced)."""

    case_name: str
    dt: float  # integration step, s
    solve_tol: float  # network solve tolerance (max |change| of a branch voltage, pu)
    inverter_numbers: tuple[int, ...]
    gfm_positions: tuple[int, ...]  # where each GFM sits in inverter order
    gfl_positions: tuple[int, ...]
    terminal_order: tuple[int, ...]  # gathers inverter-order terminal phases from [GFM phases, GFL phases]
    emf_follows_set_points: bool  # a GFM has k_pv != 0, so its EMF moves with Vset at once

    def __hash__(self) -> int:
        return hash((self.case_name, self.dt, self.solve_tol, self.inverter_numbers))


class Model(struct.PyTreeNode):
    """Everything one integration step needs; a pytree, so parameters can be batched or differentiated."""

    network: Network  # GFLs as constant-current branches
    gfm: GridFormingParams
    gfl: GridFollowingParams
    gfm_terminal_from_source: jax.Array  # rows of node_from_source for the GFM terminal phases
    gfm_terminal_from_branch: jax.Array
    gfm_filter_admittance: jax.Array  # (2, n_gfm) on the kVA base
    branch_sensitivity: jax.Array  # d(branch voltage)/d(stacked inputs) at the steady state
    omega_base: jax.Array  # rad/s
    gfm_sensor_anchor: jax.Array  # (n_gfm,) V_0: the mean terminal magnitude about which each sensor's gain acts
    w_inverse: jax.Array  # (n_x, n_x): (I - dt/2 J)^-1, J the state Jacobian at the steady state
    steady_state: DeviceState
    steady_outputs: Outputs
    steady_warm: WarmStart
    info: ModelInfo = struct.field(pytree_node=False)

    @property
    def n_gfm(self) -> int:
        return len(self.info.gfm_positions)

    def nominal_set_points(self) -> SetPoints:
        return SetPoints(v_set=self.gfm.v_set, p_set=self.gfm.p_set)

    def gfl_power_set(self, set_points: SetPoints) -> jax.Array:
        """(2, n_gfl) the GFLs' P + jQ set-points under ``set_points.gfl_scale``."""
        if set_points.gfl_scale is None:
            return self.gfl.s_set
        return self.gfl.s_set * set_points.gfl_scale


def limited(model: Model, set_points: SetPoints) -> SetPoints:
    """The set-point limiter: what the droops see (the load and GFL inputs pass unchanged)."""
    return set_points.replace(
        v_set=jnp.clip(set_points.v_set, model.gfm.v_set_min, model.gfm.v_set_max),
        p_set=jnp.clip(set_points.p_set, model.gfm.p_set_min, model.gfm.p_set_max),
    )


def _voltage_error(model: Model, state: DeviceState, set_points: SetPoints) -> jax.Array:
    v_ref = set_points.v_set - model.gfm.m_q * (state.q_meas - model.gfm.q_set)
    return v_ref - state.v_meas


def emf_magnitude(model: Model, state: DeviceState, set_points: SetPoints) -> jax.Array:
    error = _voltage_error(model, state, limited(model, set_points))
    return jnp.clip(state.v_integral + model.gfm.k_pv * error, model.gfm.e_min, model.gfm.e_max)


def frequency(model: Model, state: DeviceState, set_points: SetPoints) -> jax.Array:
    return 1.0 + model.gfm.m_p * (limited(model, set_points).p_set - state.p_meas)


def network_inputs(model: Model, state: DeviceState, set_points: SetPoints) -> pf.PowerFlowInputs:
    return _network_inputs(state, emf_magnitude(model, state, set_points), set_points.load_scale)


def _network_inputs(state: DeviceState, emf: jax.Array, load_scale: jax.Array | None = None) -> pf.PowerFlowInputs:
    # Angles are taken about their mean: the network solution is invariant to a common rotation, and this
    # keeps consecutive solutions (the warm starts) aligned while the islanded frequency drifts.
    angle = state.angle - jnp.mean(state.angle)
    return pf.PowerFlowInputs(
        source=emf_phasors(emf, angle),
        load_scale=jnp.ones((), state.angle.dtype) if load_scale is None else jnp.asarray(load_scale),
        gfl_power=state.gfl_current,
    )


def _stacked_inputs(inputs: pf.PowerFlowInputs) -> jax.Array:
    return jnp.concatenate([inputs.source.reshape(-1), inputs.gfl_power.reshape(-1)])


def solve_network(
    model: Model, state: DeviceState, set_points: SetPoints, warm: WarmStart
) -> tuple[Outputs, WarmStart]:
    """Solve the network for the devices' state and read what the devices measure.

    The solve starts from a first-order prediction, the last solution moved by the steady-state
    sensitivity of the branch voltages to the inputs; from there it usually converges in one iteration.
    The prediction does not see ``set_points.load_scale``: the step a load changes takes a few iterations more.
    """
    net = model.network
    emf = emf_magnitude(model, state, set_points)
    inputs = _network_inputs(state, emf, set_points.load_scale)
    stacked = _stacked_inputs(inputs)
    guess = warm.branch_voltage + (model.branch_sensitivity @ (stacked - warm.inputs)).reshape(2, -1)
    solution = pf.solve(net, inputs, guess, tol=model.info.solve_tol)
    injection = pf.branch_injection(net, inputs, solution.branch_voltage)
    gfm_terminal = pf.apply_block(model.gfm_terminal_from_source, inputs.source) + pf.apply_block(
        model.gfm_terminal_from_branch, injection
    )
    # A GFL is a wye branch on its terminal's phases: its branch voltage is its terminal voltage.
    gfl_terminal = solution.branch_voltage[:, net.n_branches - 3 * net.n_gfl :]
    terminal = jnp.concatenate([pf.magnitude(gfm_terminal), pf.magnitude(gfl_terminal)])
    terminal = terminal[jnp.array(model.info.terminal_order)].reshape(-1, 3)
    # Current through the filter, E - V over the filter impedance, per phase.
    e_re, e_im = inputs.source
    d_re, d_im = e_re - gfm_terminal[0], e_im - gfm_terminal[1]
    y_re, y_im = jnp.repeat(model.gfm_filter_admittance, 3, axis=-1)
    current = jnp.stack([y_re * d_re - y_im * d_im, y_re * d_im + y_im * d_re]).reshape(2, -1, 3)
    p, q = terminal_power(gfm_terminal.reshape(2, -1, 3), current, model.gfm.rating_pu)
    outputs = Outputs(
        terminal_voltage=terminal,
        p=p,
        q=q,
        emf=emf,
        frequency=frequency(model, state, set_points),
        converged=solution.converged,
        iterations=solution.iterations,
    )
    return outputs, WarmStart(solution.branch_voltage, stacked)


def derivative(model: Model, state: DeviceState, set_points: SetPoints, outputs: Outputs) -> DeviceState:
    """Time derivative of the device state, given the network solution at that state."""
    gfm = model.gfm
    limits = limited(model, set_points)
    error = _voltage_error(model, state, limits)
    unclipped = state.v_integral + gfm.k_pv * error
    winding_up = ((unclipped >= gfm.e_max) & (error > 0)) | ((unclipped <= gfm.e_min) & (error < 0))
    terminal_gfm = outputs.terminal_voltage[jnp.array(model.info.gfm_positions)]
    terminal_gfl = outputs.terminal_voltage[jnp.array(model.info.gfl_positions)]
    v_gfl = jnp.mean(terminal_gfl, axis=-1)
    v_terminal = jnp.mean(terminal_gfm, axis=-1)
    # The sensor's reading; with a gain of exactly 1 it is the terminal magnitude to the bit.
    v_sensed = v_terminal + (gfm.v_sensor_gain - 1.0) * (v_terminal - model.gfm_sensor_anchor)
    return DeviceState(
        angle=model.omega_base * gfm.m_p * (limits.p_set - state.p_meas),
        v_integral=jnp.where(winding_up, 0.0, gfm.k_iv * error),
        p_meas=(outputs.p - state.p_meas) / gfm.t_p,
        q_meas=(outputs.q - state.q_meas) / gfm.t_q,
        v_meas=(v_sensed - state.v_meas) / gfm.t_v,
        gfl_current=(model.gfl_power_set(set_points) / v_gfl - state.gfl_current) / model.gfl.t_current,
    )


class StepStatus(struct.PyTreeNode):
    converged: jax.Array  # bool: every network solve of the step(s) converged
    max_iterations: jax.Array  # int32: the most fixed-point iterations one solve took


def _merge(a: StepStatus, b: StepStatus) -> StepStatus:
    return StepStatus(a.converged & b.converged, jnp.maximum(a.max_iterations, b.max_iterations))


def integration_step(
    model: Model, state: DeviceState, outputs: Outputs, warm: WarmStart, set_points: SetPoints
) -> tuple[DeviceState, Outputs, WarmStart, StepStatus]:
    """One step of ``model.info.dt`` with the set-points held: ``x += dt (I - dt/2 J)^-1 f(x)``.

    ``outputs`` is the network solution at ``state``; the step returns the solution at the new state, which
    the next step starts from, so each step costs exactly one network solve.
    """
    x, unravel = ravel_pytree(state)
    f, _ = ravel_pytree(derivative(model, state, set_points, outputs))
    state = unravel(x + model.info.dt * (model.w_inverse @ f))
    outputs, warm = solve_network(model, state, set_points, warm)
    return state, outputs, warm, StepStatus(outputs.converged, outputs.iterations)


def advance(
    model: Model, state: DeviceState, outputs: Outputs, warm: WarmStart, set_points: SetPoints
) -> tuple[DeviceState, Outputs, WarmStart, StepStatus]:
    """Integrate over ``n`` steps, set-points given per step (leading axis ``n``), inside one ``lax.scan``.

    Every input of :class:`SetPoints` is per step: ``v_set``, ``p_set`` (n, n_gfm), and, when given,
    ``load_scale`` (n,) and ``gfl_scale`` (n, n_gfl), so a load or GFL step switches on at an integration step.

    ``outputs`` and ``warm`` are the network solution at ``state`` (from the previous interval, or the
    model's steady state). Returns the final state, the outputs and warm start there, and the status over
    every solve.
    """
    chex.assert_rank(set_points.v_set, 2)
    status = StepStatus(jnp.array(True), jnp.int32(0))
    if model.info.emf_follows_set_points:
        # With a proportional voltage gain the EMF jumps with Vset: re-solve for the new set-points.
        first = jax.tree_util.tree_map(lambda leaf: leaf[0], set_points)
        outputs, warm = solve_network(model, state, first, warm)
        status = StepStatus(outputs.converged, outputs.iterations)

    def body(carry, step_set_points):
        s, outputs, warm, status = carry
        s, outputs, warm, step_status = integration_step(model, s, outputs, warm, step_set_points)
        return (s, outputs, warm, _merge(status, step_status)), None

    (state, outputs, warm, status), _ = jax.lax.scan(body, (state, outputs, warm, status), set_points)
    return state, outputs, warm, status


# --- building a model ---------------------------------------------------------------------------------


def _real_rows(network: Network, nodes: tuple[str, ...]) -> np.ndarray:
    n = len(network.info.node_phases)
    rows = np.array([network.info.index(node, p) for node in nodes for p in "ABC"])
    return np.concatenate([rows, n + rows])


def _with_current_source_gfls(network: Network) -> Network:
    n_gfl_branches = 3 * network.n_gfl
    is_current = network.branch_is_current.at[network.n_branches - n_gfl_branches :].set(1.0)
    # What Network.replace does (a struct.dataclass, whose replace mypy does not see).
    return dataclasses.replace(network, branch_is_current=is_current)


def _branch_sensitivity(network: Network, inputs: pf.PowerFlowInputs, branch_voltage: jax.Array) -> jax.Array:
    """dU/d(inputs) at a solution of ``U = F(U, inputs)``: ``(I - dF/dU)^-1 dF/d(inputs)``."""
    stacked = _stacked_inputs(inputs)
    n_src = inputs.source.size

    def unstack(flat: jax.Array) -> pf.PowerFlowInputs:
        # What PowerFlowInputs.replace does (a struct.dataclass, whose replace mypy does not see).
        return dataclasses.replace(inputs, source=flat[:n_src].reshape(2, -1), gfl_power=flat[n_src:].reshape(2, -1))

    def fixed_point_map(u: jax.Array, flat: jax.Array) -> jax.Array:
        return pf.fixed_point_map(u, (network, unstack(flat))).reshape(-1)

    d_u = jax.jacfwd(fixed_point_map, argnums=0)(branch_voltage, stacked).reshape(branch_voltage.size, -1)
    d_in = jax.jacfwd(fixed_point_map, argnums=1)(branch_voltage, stacked)
    return jnp.linalg.solve(jnp.eye(d_u.shape[0], dtype=d_u.dtype) - d_u, d_in)


def build_model(
    case: Case,
    *,
    dt: float,
    solve_tol: float = DEFAULT_SOLVE_TOL,
    network: Network | None = None,
    dtype: jnp.dtype = jnp.float32,
) -> Model:
    """The dynamic model of an islanded case, at its droop steady state, for integration step ``dt`` (s).

    The steady state, the input sensitivity of the network solution and the Jacobian behind the W-method
    are computed in float64, then everything is cast to ``dtype``.
    """
    if not case.islanded:
        raise ValueError(f"case {case.name} has a stiff source: the dynamic model needs grid-forming inverters")
    if not dt > 0:
        raise ValueError(f"integration step dt must be positive, got {dt}")
    network = build_network(case) if network is None else network
    steady = solve_islanded(case, network)
    info = _model_info(case, dt, solve_tol)
    with jax.enable_x64(True):
        model = _linearized(_steady_model(case, network, steady, info), steady, dt)
        model = jax.tree_util.tree_map(lambda leaf: leaf.astype(dtype) if _is_float(leaf) else leaf, model)
    # The steady outputs again, in ``dtype``'s own arithmetic: what an episode without attack observes.
    outputs, _ = jax.jit(solve_network)(model, model.steady_state, model.nominal_set_points(), model.steady_warm)
    return model.replace(steady_outputs=outputs)


def _model_info(case: Case, dt: float, solve_tol: float) -> ModelInfo:
    """The static description of the model: the inverters' numbers and kinds and where their terminals sit."""
    inverters = case.inverters
    gfm_positions = tuple(k for k, inv in enumerate(inverters) if inv.kind == "gfm")
    gfl_positions = tuple(k for k, inv in enumerate(inverters) if inv.kind == "gfl")
    # Terminal phases are computed as [GFM phases..., GFL phases...]; this gathers them into inverter order.
    computed = [3 * k + p for k in gfm_positions + gfl_positions for p in range(3)]
    terminal_order = tuple(int(i) for i in np.argsort(computed))
    return ModelInfo(
        case_name=case.name,
        dt=float(dt),
        solve_tol=float(solve_tol),
        inverter_numbers=tuple(inv.number for inv in inverters),
        gfm_positions=gfm_positions,
        gfl_positions=gfl_positions,
        terminal_order=terminal_order,
        emf_follows_set_points=any(g.forming.kpv != 0 for g in case.gfms),
    )


def _steady_model(case: Case, network: Network, steady: IslandedSteadyState, info: ModelInfo) -> Model:
    """The float64 model at the PQ steady state, GFLs as current sources at their steady currents; its
    sensitivity, W-method inverse and steady outputs are left for :func:`_linearized`."""
    gfm_rows = _real_rows(network, tuple(g.node for g in case.gfms))
    z_filter = np.array([filter_impedance_pu(case, g) for g in case.gfms])
    f64 = jnp.float64
    net64 = _with_current_source_gfls(network.astype(f64))
    gfm = grid_forming_params(case, f64)
    gfl = grid_following_params(case, f64)
    node_voltage = jax.jit(pf.node_voltages)(network.astype(f64), steady.inputs, steady.solution)
    gfl_terminal = np.array([[network.info.index(g.node, p) for p in "ABC"] for g in case.gfls])
    v_gfl = jnp.mean(pf.magnitude(node_voltage[:, gfl_terminal]), axis=-1)
    state = DeviceState(
        angle=jnp.asarray(steady.emf_angle_rad),
        v_integral=jnp.asarray(steady.emf_magnitude),
        p_meas=jnp.asarray(steady.p_pu),
        q_meas=jnp.asarray(steady.q_pu),
        v_meas=jnp.asarray(steady.v_meas_pu),
        gfl_current=gfl.s_set / v_gfl,
    )
    return Model(
        network=net64,
        gfm=gfm,
        gfl=gfl,
        gfm_terminal_from_source=net64.node_from_source[gfm_rows],
        gfm_terminal_from_branch=net64.node_from_branch[gfm_rows],
        gfm_filter_admittance=jnp.asarray(np.stack([(1 / z_filter).real, (1 / z_filter).imag])),
        branch_sensitivity=jnp.zeros((0, 0)),
        omega_base=jnp.asarray(2.0 * np.pi * case.base.frequency_hz),
        gfm_sensor_anchor=jnp.asarray(steady.v_meas_pu),
        w_inverse=jnp.zeros((0, 0)),
        steady_state=state,
        # Filled in by _settle; nothing before it reads the steady outputs.
        steady_outputs=cast(Outputs, None),
        steady_warm=WarmStart(steady.solution.branch_voltage, jnp.zeros(0)),
        info=info,
    )


def _linearized(model: Model, steady: IslandedSteadyState, dt: float) -> Model:
    """``model`` with its network sensitivity and warm start at the current-source GFLs' solution, settled on
    its own equilibrium, and the W-method inverse for step ``dt`` (float64, inside ``jax.enable_x64``)."""
    net64, state = model.network, model.steady_state
    inputs = network_inputs(model, state, model.nominal_set_points())
    # The current-source GFLs at their steady currents deliver the PQ steady state's powers.
    branch_voltage = jax.jit(pf.solve)(net64, inputs, steady.solution.branch_voltage).branch_voltage
    model = model.replace(
        branch_sensitivity=jax.jit(_branch_sensitivity)(net64, inputs, branch_voltage),
        steady_warm=WarmStart(branch_voltage, _stacked_inputs(inputs)),
    )
    jacobian = np.asarray(state_jacobian(model, state, model.nominal_set_points()))
    model = _settle(model, jacobian)
    w_inverse = np.linalg.inv(np.eye(jacobian.shape[0]) - 0.5 * dt * jacobian)
    return model.replace(w_inverse=jnp.asarray(w_inverse))


def _settle(model: Model, jacobian: np.ndarray, iterations: int = 4) -> Model:
    """Newton's method on the model's own equilibrium: every derivative zero but the angles', which share
    one drift rate ``w`` (the islanded frequency offset); GFM 1's angle stays put.

    The PQ steady state the model starts from is the equilibrium of per-phase constant-power GFLs; with
    balanced current sources the equilibrium moves slightly, and this finds it.
    """
    set_points = model.nominal_set_points()
    solve = jax.jit(solve_network)
    state, warm = model.steady_state, model.steady_warm
    n_x, n_gfm = jacobian.shape[0], model.n_gfm
    is_angle = np.zeros(n_x)
    is_angle[:n_gfm] = 1.0  # ravel order: the angles come first
    system = np.zeros((n_x + 1, n_x + 1))
    system[:n_x, :n_x] = jacobian
    system[:n_x, n_x] = -is_angle
    system[n_x, 0] = 1.0
    drift = 0.0
    for _ in range(iterations):
        outputs, warm = solve(model, state, set_points, warm)
        x, unravel = ravel_pytree(state)
        f, _ = ravel_pytree(derivative(model, state, set_points, outputs))
        step = np.linalg.solve(system, np.concatenate([-(np.asarray(f) - drift * is_angle), [0.0]]))
        state, drift = unravel(x + step[:n_x]), drift + float(step[n_x])
    outputs, warm = solve(model, state, set_points, warm)
    return model.replace(steady_state=state, steady_outputs=outputs, steady_warm=warm)


def _is_float(leaf: jax.Array) -> bool:
    return jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating)


def state_jacobian(model: Model, state: DeviceState, set_points: SetPoints) -> jax.Array:
    """d(state derivative)/d(state), flattened, through the network solution (implicit differentiation)."""
    x, unravel = ravel_pytree(state)

    def f(flat: jax.Array) -> jax.Array:
        s = unravel(flat)
        outputs, _ = solve_network(model, s, set_points, model.steady_warm)
        return ravel_pytree(derivative(model, s, set_points, outputs))[0]

    return jax.jit(jax.jacrev(f))(x)


__all__ = [
    "DeviceState",
    "Model",
    "ModelInfo",
    "Outputs",
    "SetPoints",
    "StepStatus",
    "WarmStart",
    "advance",
    "build_model",
    "derivative",
    "integration_step",
    "limited",
    "solve_network",
    "state_jacobian",
]
