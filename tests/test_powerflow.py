"""The power flow against OpenDSS, and its JAX contract: jit, vmap, warm start, status flags, gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.grid import powerflow as pf
from jaxmg.grid.network_model import unsplit
from validate.opendss.crosscheck import compare


@pytest.mark.parametrize(
    "case_name, x64, bound",
    [("ieee123", True, 1e-5), ("ieee123", False, 1e-4), ("ieee123_3mg", True, 1e-5), ("ieee123_3mg", False, 1e-4)],
)
def test_matches_opendss_node_by_node(case_name, x64, bound, request):
    case = request.getfixturevalue("standard_case" if case_name == "ieee123" else "islanded_case")
    result = compare(case, x64=x64)
    summary = result.summary()
    assert summary["node_phases"] == len(result.node_phases) > 260
    assert summary["max_abs_dv_pu"] <= bound, summary
    assert summary["max_angle_error_deg"] <= 100 * bound


def test_losses_match_opendss(standard_case, standard_network):
    """The power accounting (load models at solved voltages, source power) against OpenDSS's own."""
    from jaxmg.grid.powerflow.summary import summarize
    from validate.opendss.crosscheck import compile_opendss
    from validate.opendss.export import export_dss

    with jax.enable_x64(True):
        network = standard_network.astype(jnp.float64)
        inputs = pf.nominal_inputs(network)
        solution = pf.solve(network, inputs)
        v = unsplit(pf.node_voltages(network, inputs, solution))
        current = unsplit(pf.source_currents(network, inputs, solution))
    summary = summarize(standard_case, network.info, v, current, 0j)
    circuit = compile_opendss(export_dss(standard_case))
    circuit.Solution.Solve()
    assert circuit.Solution.Converged
    dss_losses_kw = circuit.Losses[0] / 1000.0
    dss_source_kw = -circuit.TotalPower[0]
    assert summary.source_kva.real == pytest.approx(dss_source_kw, abs=0.05)
    assert summary.losses_kva.real == pytest.approx(dss_losses_kw, abs=0.05)
    assert 3400 < summary.load_kva.real < 3600


def test_float32_is_the_default(standard_network):
    solution = jax.jit(pf.solve)(standard_network, pf.nominal_inputs(standard_network))
    assert solution.branch_voltage.dtype == jnp.float32
    assert bool(solution.converged)
    assert int(solution.iterations) <= 10


def test_vmap_over_a_batch_equals_single_solves(standard_network):
    base = pf.nominal_inputs(standard_network)
    scales = jnp.array([0.5, 0.8, 1.0, 1.2], jnp.float32)
    batch = jax.vmap(lambda s: base.replace(load_scale=s))(scales)
    solutions = jax.jit(jax.vmap(pf.solve, in_axes=(None, 0)))(standard_network, batch)
    assert solutions.branch_voltage.shape == (4, 2, standard_network.n_branches)
    assert bool(jnp.all(solutions.converged))
    for k, scale in enumerate(scales):
        single = pf.solve(standard_network, base.replace(load_scale=scale))
        np.testing.assert_allclose(solutions.branch_voltage[k], single.branch_voltage, atol=2e-6)
    # Heavier load, lower voltage at the far end.
    far = standard_network.info.index("114", "A")
    v_far = jax.vmap(lambda i, s: pf.magnitude(pf.node_voltages(standard_network, i, s))[far])(batch, solutions)
    assert bool(jnp.all(jnp.diff(v_far) < 0))


def test_warm_start_needs_fewer_iterations(standard_network):
    inputs = pf.nominal_inputs(standard_network)
    cold = pf.solve(standard_network, inputs)
    nudged = inputs.replace(load_scale=jnp.float32(1.01))
    warm = pf.solve(standard_network, nudged, init=cold.branch_voltage)
    assert bool(warm.converged)
    assert int(warm.iterations) < int(cold.iterations)


def test_divergence_is_a_status_not_a_silent_nan(standard_network):
    inputs = pf.nominal_inputs(standard_network).replace(load_scale=jnp.float32(40.0))
    solution = jax.jit(pf.solve)(standard_network, inputs)
    assert not bool(solution.converged)
    assert int(solution.iterations) <= pf.DEFAULT_MAX_ITER
    # Under vmap the flag is per member: the sane members of a batch still converge.
    batch = jax.vmap(lambda s: inputs.replace(load_scale=s))(jnp.array([1.0, 40.0], jnp.float32))
    flags = jax.vmap(pf.solve, in_axes=(None, 0))(standard_network, batch).converged
    assert flags.tolist() == [True, False]


def test_bad_input_shapes_are_refused(standard_network):
    inputs = pf.nominal_inputs(standard_network)
    with pytest.raises(AssertionError):
        pf.solve(standard_network, inputs.replace(source=jnp.zeros((2, 4), jnp.float32)))


def _finite_difference(f, x, eps):
    return (f(x + eps) - f(x - eps)) / (2 * eps)


@pytest.mark.slow
def test_gradients_match_finite_differences(standard_network, islanded_network, islanded_steady):
    """d(voltage deviation)/d(load scale, source voltage, GFL set-point) against central differences."""
    with jax.enable_x64(True):
        network = standard_network.astype(jnp.float64)
        base = pf.nominal_inputs(network)
        far = network.info.index("114", "A")

        def far_voltage(inputs):
            solution = pf.solve(network, inputs)
            return pf.magnitude(pf.node_voltages(network, inputs, solution))[far]

        by_scale = lambda s: far_voltage(base.replace(load_scale=s))  # noqa: E731
        grad = jax.grad(by_scale)(jnp.float64(1.0))
        assert float(grad) == pytest.approx(float(_finite_difference(by_scale, 1.0, 1e-5)), rel=1e-6)
        assert float(grad) < 0

        by_source = lambda a: far_voltage(base.replace(source=base.source * a))  # noqa: E731
        grad = jax.grad(by_source)(jnp.float64(1.0))
        assert float(grad) == pytest.approx(float(_finite_difference(by_source, 1.0, 1e-6)), rel=1e-6)

        island = islanded_network.astype(jnp.float64)
        inputs = islanded_steady.inputs
        node = island.info.index("76", "A")

        def deviation(p_gfl):
            gfl = inputs.gfl_power.at[0, 4].set(p_gfl)  # inverter 8 (the fifth GFL) at node 76
            trial = inputs.replace(gfl_power=gfl)
            v = pf.magnitude(pf.node_voltages(island, trial, pf.solve(island, trial)))
            return jnp.sum((v - 1.0) ** 2) + v[node]

        p0 = inputs.gfl_power[0, 4]
        grad = jax.grad(deviation)(p0)
        assert float(grad) == pytest.approx(float(_finite_difference(deviation, p0, 1e-6)), rel=1e-5)
        assert float(grad) > 0  # more local generation raises the voltage at 76


def test_vmap_over_emfs_and_gfl_set_points(islanded_network, islanded_steady):
    """Batches of device set-points: a higher GFM EMF or more GFL reactive power raises voltages."""
    base = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), islanded_steady.inputs)
    emf_gain = jnp.array([0.99, 1.0, 1.01], jnp.float32)
    q_extra = jnp.array([0.0, 0.02, 0.04], jnp.float32)  # per unit of the 1000 kVA base, every GFL
    batch = jax.vmap(lambda a, q: base.replace(source=base.source * a, gfl_power=base.gfl_power.at[1].add(q)))(
        emf_gain, q_extra
    )
    solutions = jax.jit(jax.vmap(pf.solve, in_axes=(None, 0)))(islanded_network, batch)
    assert bool(jnp.all(solutions.converged))
    v = jax.vmap(lambda i, s: pf.magnitude(pf.node_voltages(islanded_network, i, s)))(batch, solutions)
    assert bool(jnp.all(v[1] > v[0])) and bool(jnp.all(v[2] > v[1]))


def test_gradient_through_a_solve_that_did_not_converge_is_nan(standard_network):
    def loss(load_scale, max_iter):
        inputs = pf.nominal_inputs(standard_network).replace(load_scale=load_scale)
        solution = pf.solve(standard_network, inputs, max_iter=max_iter)
        return jnp.sum(solution.branch_voltage**2), solution.converged

    scale = jnp.float32(1.0)
    grad_one, converged_one = jax.grad(loss, has_aux=True)(scale, 1)
    grad_full, converged_full = jax.grad(loss, has_aux=True)(scale, pf.DEFAULT_MAX_ITER)
    assert not bool(converged_one) and bool(converged_full)
    assert bool(jnp.isnan(grad_one)), "a gradient at a point that is not the solution must not pass for one"
    assert bool(jnp.isfinite(grad_full)) and float(grad_full) != 0.0
