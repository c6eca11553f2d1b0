"""The islanded three-microgrid operating point: droop equations hold, and it is physically sane."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.grid import powerflow as pf
from jaxmg.grid.devices import grid_forming_params
from jaxmg.grid.steady_state import gfm_terminal_quantities, gfm_terminal_rows

pytestmark = pytest.mark.unit


def test_droop_equations_hold(islanded_case, islanded_network, islanded_steady):
    with jax.enable_x64(True):
        table = jax.tree_util.tree_map(np.asarray, grid_forming_params(islanded_case, jnp.float64))
    st = islanded_steady
    assert st.mismatch < 1e-9
    # Equal droops and set-points: the GFMs share the power equally.
    np.testing.assert_allclose(st.p_pu, st.p_pu[0], rtol=1e-9)
    np.testing.assert_allclose(st.frequency_pu - 1.0, -table.m_p * (st.p_pu - table.p_set), atol=1e-12)
    np.testing.assert_allclose(st.v_meas_pu, table.v_set - table.m_q * (st.q_pu - table.q_set), atol=1e-12)
    assert abs(st.frequency_pu - 1.0) < 1e-3


def test_operating_point_is_physically_sane(islanded_case, islanded_network, islanded_steady):
    with jax.enable_x64(True):
        network = islanded_network.astype(jnp.float64)
        v = np.asarray(pf.magnitude(pf.node_voltages(network, islanded_steady.inputs, islanded_steady.solution)))
    assert v.min() >= 0.95 and v.max() <= 1.05
    loading = np.hypot(islanded_steady.p_pu, islanded_steady.q_pu)
    assert np.all(loading < 0.8), loading  # every GFM keeps at least 20 % headroom for attacks
    for inv in islanded_case.gfls:
        assert abs(complex(inv.p_set_kw, inv.q_set_kvar)) < 0.9 * inv.rating_kva
    # Generation balances load + losses: GFM output covers what the GFLs do not.
    gfm_kw = float(np.sum(islanded_steady.p_pu * np.array([g.rating_kva for g in islanded_case.gfms])))
    gfl_kw = sum(g.p_set_kw for g in islanded_case.gfls)
    assert gfm_kw + gfl_kw == pytest.approx(0.8 * 3490, rel=0.02)


def test_float32_reproduces_the_float64_operating_point(islanded_case, islanded_network, islanded_steady):
    rating = grid_forming_params(islanded_case).rating_pu
    rows = gfm_terminal_rows(islanded_case, islanded_network)
    inputs = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), islanded_steady.inputs)
    solution = pf.solve(islanded_network, inputs)
    p, q, v = gfm_terminal_quantities(islanded_network, rating, rows, inputs, solution)
    np.testing.assert_allclose(p, islanded_steady.p_pu, atol=1e-4)
    np.testing.assert_allclose(q, islanded_steady.q_pu, atol=1e-4)
    np.testing.assert_allclose(v, islanded_steady.v_meas_pu, atol=1e-5)


def test_grid_connected_case_has_no_droop_steady_state(standard_case, standard_network):
    from jaxmg.grid.steady_state import solve_islanded

    with pytest.raises(ValueError, match="stiff source"):
        solve_islanded(standard_case, standard_network)
