"""The one attack rule: its NumPy twin (the GridLAB-D federate's) gives exactly the JAX offsets."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.env.attacks import scenarios, set_point_offsets, set_point_offsets_numpy

N_SCENARIOS = 3000
N_GFM = 3
DT = 0.02


def _random_scenarios(n: int, seed: int):
    rng = np.random.default_rng(seed)
    start = rng.uniform(0.0, 4.0, n)
    duration = rng.uniform(0.0, 4.0, n)
    # A third of them on the grid's half and whole points and on the 1 ms grid, where rounding decides.
    snapped = rng.random(n) < 1 / 3
    start[snapped] = rng.integers(0, 400, snapped.sum()) * rng.choice([0.01, 0.001], snapped.sum())
    duration[snapped] = rng.integers(0, 400, snapped.sum()) * rng.choice([0.01, 0.001], snapped.sum())
    return scenarios(
        gfm_index=rng.integers(0, N_GFM, n),
        dv=rng.uniform(-0.1, 0.1, n),
        dp=rng.uniform(-0.2, 0.2, n),
        start_s=start,
        duration_s=duration,
    )


@pytest.mark.parametrize("grid_s", [DT, 1e-3], ids=["20ms", "1ms"])
def test_the_numpy_twin_gives_exactly_the_jax_offsets(grid_s):
    table = _random_scenarios(N_SCENARIOS, seed=round(1 / grid_s))
    time_s = jnp.arange(round(4.5 / grid_s)) * grid_s
    offsets = jax.jit(jax.vmap(lambda s: set_point_offsets(s, time_s, DT, N_GFM)))
    dv_jax, dp_jax = (np.asarray(x) for x in offsets(table))
    times = np.asarray(time_s)
    fields = {f: np.asarray(getattr(table, f)) for f in ("gfm_index", "dv", "dp", "start_s", "duration_s")}
    switched = 0
    for k in range(N_SCENARIOS):
        scenario = table.replace(**{f: v[k] for f, v in fields.items()})
        dv, dp = set_point_offsets_numpy(scenario, times, DT, N_GFM)
        assert dv.dtype == dp.dtype == np.float32
        np.testing.assert_array_equal(dv, dv_jax[k], err_msg=f"scenario {k}: {scenario}")
        np.testing.assert_array_equal(dp, dp_jax[k], err_msg=f"scenario {k}: {scenario}")
        switched += bool(np.any(dv != 0.0))
    assert switched > N_SCENARIOS // 2  # most attacks switch on inside the span compared


def test_an_attack_switches_at_the_integration_step_nearest_its_instant():
    time_s = np.arange(100) * 1e-3  # GridLAB-D's 1 ms steps
    for start, on in ((0.005, 0.0), (0.015, 0.02), (0.031, 0.04)):
        attack = scenarios(gfm_index=[1], dv=[0.05], dp=[0.1], start_s=[start], duration_s=[0.04]).take(0)
        dv, dp = set_point_offsets_numpy(attack, time_s, DT, N_GFM)
        active = np.flatnonzero(dv[:, 1])
        assert time_s[active[0]] == pytest.approx(on)
        assert time_s[active[-1] + 1] == pytest.approx(on + 0.04)  # its end moves with it: two whole steps
        assert np.all(dp[active, 1] == np.float32(0.1)) and not np.any(dv[:, [0, 2]])
