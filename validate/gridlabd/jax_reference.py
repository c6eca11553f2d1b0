"""The JAX side of a GridLAB-D comparison: the same case and attack, integration step by integration step.

:func:`trace` integrates the model with the GFM set-points an attack gives (:func:`set_point_schedule`, no
controller) and keeps every step's outputs, finer than the environment's control interval, so trajectories can
be laid over GridLAB-D's. :func:`gfm_terminal_phasors` gives the steady-state GFM terminal voltages that the GLM export
starts GridLAB-D's power flow from; :func:`steady_node_voltages` every node-phase of that steady state.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxmg.dynamics.model import Model, SetPoints, integration_step
from jaxmg.env.attacks import Scenario, set_point_offsets
from jaxmg.grid import powerflow as pf
from jaxmg.grid.case import Case
from jaxmg.grid.network import build_network
from jaxmg.grid.network_model import Network
from jaxmg.grid.steady_state import IslandedSteadyState, gfm_terminal_rows, solve_islanded


@dataclass(frozen=True)
class Trace:
    """Outputs after each integration step (leading axis: steps)."""

    time_s: np.ndarray  # (T,) end of each step
    terminal_voltage: np.ndarray  # (T, n_inv, 3) pu
    gfm_p: np.ndarray  # (T, n_gfm) per unit of rating
    gfm_q: np.ndarray
    gfm_frequency: np.ndarray  # (T, n_gfm) pu
    gfm_emf: np.ndarray


def steady_node_voltages(case: Case, network: Network | None = None) -> tuple[np.ndarray, IslandedSteadyState]:
    """Every node-phase voltage (complex pu, ``network.info.node_phases`` order) of the droop steady state,
    and the steady state itself (float64). ``network``: the case's, if already built."""
    network = build_network(case) if network is None else network
    steady = solve_islanded(case, network)
    with jax.enable_x64(True):
        voltage = np.asarray(pf.node_voltages(network.astype(jnp.float64), steady.inputs, steady.solution))
    return voltage[0] + 1j * voltage[1], steady


def gfm_terminal_phasors(case: Case) -> np.ndarray:
    """(n_gfm, 3) complex per-unit terminal voltages of the GFMs at the droop steady state (float64)."""
    network = build_network(case)
    voltage, _ = steady_node_voltages(case, network)
    return voltage[gfm_terminal_rows(case, network)]


def set_point_schedule(model: Model, n_steps: int, scenario: Scenario) -> SetPoints:
    """Per-step set-points from the steady state's start: nominal plus the attack's offsets (no controller)."""
    dt = model.info.dt
    dv, dp = set_point_offsets(scenario, jnp.arange(n_steps) * dt, dt, model.n_gfm)
    nominal = model.nominal_set_points()
    return SetPoints(v_set=nominal.v_set + dv, p_set=jnp.broadcast_to(nominal.p_set, (n_steps, model.n_gfm)) + dp)


def trace(model: Model, set_points: SetPoints) -> Trace:
    """Integrate from the steady state with per-step ``set_points`` (leading axis: steps)."""

    def body(carry, step_set_points):
        state, outputs, warm = carry
        state, outputs, warm, status = integration_step(model, state, outputs, warm, step_set_points)
        return (state, outputs, warm), (outputs, status.converged)

    run = jax.jit(lambda sp: jax.lax.scan(body, (model.steady_state, model.steady_outputs, model.steady_warm), sp))
    _, (outputs, converged) = run(set_points)
    if not bool(np.all(np.asarray(converged))):
        raise RuntimeError(f"{model.info.case_name}: a network solve failed in the JAX reference trace")
    n = set_points.v_set.shape[0]
    return Trace(
        time_s=(np.arange(n) + 1) * model.info.dt,
        terminal_voltage=np.asarray(outputs.terminal_voltage, np.float64),
        gfm_p=np.asarray(outputs.p, np.float64),
        gfm_q=np.asarray(outputs.q, np.float64),
        gfm_frequency=np.asarray(outputs.frequency, np.float64),
        gfm_emf=np.asarray(outputs.emf, np.float64),
    )


__all__ = ["Trace", "gfm_terminal_phasors", "set_point_schedule", "steady_node_voltages", "trace"]
