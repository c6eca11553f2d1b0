"""The one attack rule: its shapes and coordinated attacks, the step attacks' numbers as before, and its NumPy
twin (the GridLAB-D federate's), which gives exactly the JAX offsets."""

from __future__ import annotations

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.env.attacks import (
    ATTACK_FIELDS,
    attack_started,
    per_gfm,
    scenario_from_row,
    scenario_row,
    scenarios,
    set_point_offsets,
    set_point_offsets_numpy,
)
from jaxmg.env.attacks import TestDistribution as Distribution

pytestmark = pytest.mark.unit

N_SCENARIOS = 3000
N_GFM = 3
DT = 0.02


def _times(rng, n, size):
    """Instants in [0, 4) s, a third of them on the grid's half and whole points and on the 1 ms grid."""
    values = rng.uniform(0.0, 4.0, size)
    snapped = rng.random(size) < 1 / 3
    values[snapped] = rng.integers(0, 400, snapped.sum()) * rng.choice([0.01, 0.001], snapped.sum())
    return values


def _random_scenarios(n: int, seed: int):
    """One-GFM steps, ramps and square waves, and coordinated attacks on two or three GFMs of mixed shapes."""
    rng = np.random.default_rng(seed)
    size = (n, N_GFM)
    attacked = rng.random(size) < 0.5
    attacked[np.arange(n), rng.integers(0, N_GFM, n)] = True  # at least one GFM
    one = rng.random(n) < 0.25  # a quarter attack exactly one GFM
    attacked[one] = np.arange(N_GFM)[None, :] == rng.integers(0, N_GFM, one.sum())[:, None]
    shape = rng.integers(0, 3, size)  # 0 step, 1 ramp, 2 square wave
    ramp = np.where(shape == 1, rng.choice([rng.uniform(0.01, 3.0), 0.5, 0.04, 1.0], size), 0.0)
    period = np.where(shape == 2, rng.choice([rng.uniform(0.03, 1.5), 0.4, 0.1, 0.05], size), 0.0)
    return per_gfm(
        attacked=attacked,
        dv=rng.uniform(-0.1, 0.1, size),
        dp=rng.uniform(-0.2, 0.2, size),
        start_s=_times(rng, n, size),
        duration_s=_times(rng, n, size),
        ramp_s=ramp,
        period_s=period,
    )


# 1 ms in the slow tier, to keep the README's test command in budget
@pytest.mark.parametrize("grid_s", [DT, pytest.param(1e-3, marks=pytest.mark.slow)], ids=["20ms", "1ms"])
def test_the_numpy_twin_gives_exactly_the_jax_offsets(grid_s):
    table = _random_scenarios(N_SCENARIOS, seed=round(1 / grid_s))
    time_s = jnp.arange(round(4.5 / grid_s)) * grid_s
    offsets = jax.jit(jax.vmap(lambda s: set_point_offsets(s, time_s, DT, N_GFM)))
    dv_jax, dp_jax = (np.asarray(x) for x in offsets(table))
    times = np.asarray(time_s)
    fields = {f: np.asarray(getattr(table, f)) for f in ATTACK_FIELDS}
    switched = partial = coordinated = 0
    for k in range(N_SCENARIOS):
        scenario = table.replace(**{f: v[k] for f, v in fields.items()})
        dv, dp = set_point_offsets_numpy(scenario, times, DT, N_GFM)
        assert dv.dtype == dp.dtype == np.float32
        np.testing.assert_array_equal(dv, dv_jax[k], err_msg=f"scenario {k}: {scenario}")
        np.testing.assert_array_equal(dp, dp_jax[k], err_msg=f"scenario {k}: {scenario}")
        switched += bool(np.any(dv != 0.0))
        partial += bool(np.any((dv != 0.0) & (np.abs(dv) < np.abs(fields["dv"][k]))))  # ramps on their way up
        coordinated += int(np.sum(np.any(dv != 0.0, axis=0)) >= 2)
    assert switched > N_SCENARIOS // 2  # most attacks switch on inside the span compared
    assert partial > N_SCENARIOS // 10 and coordinated > N_SCENARIOS // 4


def _old_rule(gfm_index, dv, dp, start_s, duration_s, time_s, dt, n_gfm):
    """The rule as it was before attacks had shapes (one GFM, a step), verbatim, to hold the step numbers."""
    step_start = jnp.floor(time_s / dt + 1e-2) * dt
    active = (step_start >= start_s - 0.5 * dt) & (step_start < start_s + duration_s - 0.5 * dt)
    target = (jnp.arange(n_gfm) == gfm_index)[None, :] & active[:, None]
    return jnp.where(target, dv, 0.0), jnp.where(target, dp, 0.0)


def test_a_one_gfm_step_gives_exactly_the_offsets_and_attack_flags_of_before():
    rng = np.random.default_rng(7)
    n = 500
    gfm, dv, dp = rng.integers(0, N_GFM, n), rng.uniform(-0.1, 0.1, n), rng.uniform(-0.2, 0.2, n)
    start, duration = _times(rng, n, n), _times(rng, n, n)
    table = scenarios(gfm_index=gfm, dv=dv, dp=dp, start_s=start, duration_s=duration)
    time_s = jnp.arange(250) * DT
    new = jax.vmap(lambda s: set_point_offsets(s, time_s, DT, N_GFM))(table)
    f32 = [jnp.asarray(x, jnp.float32) for x in (dv, dp, start, duration)]
    old = jax.vmap(lambda g, *x: _old_rule(g, *x, time_s, DT, N_GFM))(jnp.asarray(gfm), *f32)
    for a, b in zip(new, old, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    ends = (jnp.arange(40) + 1) * 0.1
    started = jax.vmap(lambda s: attack_started(s, ends, DT))(table)
    np.testing.assert_array_equal(np.asarray(started), np.asarray(ends[None, :] > f32[2][:, None] + 0.5 * DT))


def test_an_attack_switches_at_the_integration_step_nearest_its_instant():
    time_s = np.arange(100) * 1e-3  # GridLAB-D's 1 ms steps
    for start, on in ((0.005, 0.0), (0.015, 0.02), (0.031, 0.04)):
        attack = scenarios(gfm_index=[1], dv=[0.05], dp=[0.1], start_s=[start], duration_s=[0.04]).take(0)
        dv, dp = set_point_offsets_numpy(attack, time_s, DT, N_GFM)
        active = np.flatnonzero(dv[:, 1])
        assert time_s[active[0]] == pytest.approx(on)
        assert time_s[active[-1] + 1] == pytest.approx(on + 0.04)  # its end moves with it: two whole steps
        assert np.all(dp[active, 1] == np.float32(0.1)) and not np.any(dv[:, [0, 2]])


def test_a_ramp_rises_linearly_from_zero_to_its_offset_over_its_ramp_time():
    attack = scenarios(gfm_index=[2], dv=[-0.04], dp=[0.2], start_s=[1.0], duration_s=[10.0], ramp_s=[2.0]).take(0)
    time_s = jnp.arange(250) * DT
    dv, dp = (np.asarray(x) for x in set_point_offsets(attack, time_s, DT, N_GFM))
    t = np.asarray(time_s)
    assert not np.any(dv[t < 0.99]) and not np.any(dv[:, :2]) and not np.any(dp[:, :2])
    at = {s: int(np.argmin(np.abs(t - s))) for s in (1.0, 1.5, 2.0, 2.5, 3.0, 4.0)}
    assert dv[at[1.0], 2] == 0.0  # on, but at 0 of its way
    assert dv[at[1.5], 2] == pytest.approx(-0.01, rel=1e-5)
    assert dv[at[2.0], 2] == pytest.approx(-0.02, rel=1e-5)  # mid-ramp: dv / 2
    assert dp[at[2.0], 2] == pytest.approx(0.1, rel=1e-5)  # the Pset offset ramps with it
    assert dv[at[2.5], 2] == pytest.approx(-0.03, rel=1e-5)
    assert dv[at[3.0], 2] == dv[at[4.0], 2] == np.float32(-0.04)  # reached, then held
    rising = dv[at[1.0] : at[3.0] + 1, 2]
    assert np.all(np.diff(rising) < 0)  # every step a little further
    # Stealthy: the first 0.5 s of a 5 % ramp over 2 s keeps the offset under 1.25 %, inside a 1 % band's reach.
    assert np.abs(dv[at[1.0] : at[1.5] + 1, 2]).max() <= 0.0125 + 1e-7


def test_an_intermittent_attack_is_an_on_off_square_wave_of_its_period():
    attack = scenarios(gfm_index=[0], dv=[0.03], dp=[0.0], start_s=[0.5], duration_s=[2.0], period_s=[0.4]).take(0)
    time_s = jnp.arange(200) * DT
    dv, _ = (np.asarray(x) for x in set_point_offsets(attack, time_s, DT, N_GFM))
    on = dv[:, 0] != 0.0
    t = np.asarray(time_s)
    edges = t[np.flatnonzero(np.diff(on.astype(int))) + 1]
    # On at 0.5 s, off 0.2 s later, on again each 0.4 s; withdrawn at 2.5 s (inside an off half: no edge there).
    np.testing.assert_allclose(edges, [0.5, 0.7, 0.9, 1.1, 1.3, 1.5, 1.7, 1.9, 2.1, 2.3], atol=1e-6)
    assert np.all(dv[on, 0] == np.float32(0.03)) and not np.any(dv[t >= 2.5])
    assert on.sum() == 50  # 1 s of 2 s, in 20 ms steps


def test_a_coordinated_attack_offsets_exactly_its_gfms_each_with_its_own_timing_and_sign():
    attack = per_gfm(
        attacked=[True, False, True],
        dv=[-0.03, 0.5, 0.04],  # the unattacked GFM's value is dropped
        dp=[0.0, 0.0, 0.1],
        start_s=[0.6, 0.2, 1.2],
        duration_s=[1.0, 9.0, 10.0],
        ramp_s=[0.0, 0.0, 1.0],
    )
    assert np.asarray(attack.dv).tolist() == pytest.approx([-0.03, 0.0, 0.04])
    assert float(attack.first_start_s) == pytest.approx(0.6)
    time_s = jnp.arange(150) * DT
    dv, dp = (np.asarray(x) for x in set_point_offsets(attack, time_s, DT, N_GFM))
    t = np.asarray(time_s)
    assert not np.any(dv[:, 1]) and not np.any(dp[:, :2])
    np.testing.assert_array_equal(dv[:, 0] != 0, (t > 0.59) & (t < 1.59))  # a step, withdrawn after 1 s
    assert np.all(dv[dv[:, 0] != 0, 0] == np.float32(-0.03))
    assert not np.any(dv[t < 1.19, 2]) and dv[round(1.7 / DT), 2] == pytest.approx(0.02, rel=1e-5)
    # Started once the first GFM's attack started, whichever GFM it is.
    ends = np.array([0.5, 0.7, 1.3])
    assert np.asarray(attack_started(attack, ends, DT)).tolist() == [False, True, True]


def test_the_rule_is_differentiable_in_its_continuous_fields_and_vmaps():
    attack = per_gfm(
        attacked=[True, True, False],
        dv=[-0.04, 0.03, 0.0],
        dp=[0.1, 0.0, 0.0],
        start_s=[0.5, 0.7, 0.0],
        duration_s=[10.0, 10.0, 0.0],
        ramp_s=[1.01, 0.0, 0.0],  # no step lands on the ramp's top, where clip's derivative is a tie
    )
    time_s = jnp.arange(100) * DT

    def total(continuous):  # the float fields (``attacked`` is a bool leaf: vjp of a mask is not defined)
        dv, dp = set_point_offsets(attack.replace(**continuous), time_s, DT, N_GFM)
        return jnp.sum(dv) + jnp.sum(dp)

    grad = SimpleNamespace(**jax.grad(total)({k: getattr(attack, k) for k in ATTACK_FIELDS[1:]}))
    t = np.asarray(time_s)
    # d sum / d dv = the sum of the shape's levels over the steps: a ramp's partial steps on GFM 0.
    levels = np.clip((t[t > 0.49] - 0.5) / 1.01, 0.0, 1.0).sum()
    assert float(grad.dv[0]) == pytest.approx(levels, rel=1e-4)
    assert float(grad.dv[1]) == pytest.approx(np.sum(t > 0.69), rel=1e-6)
    assert float(grad.dv[2]) == 0.0
    # A longer ramp lowers every partial level: d/d ramp_s = -(sum over the ramp of (t - start) / ramp^2) * dv.
    rising = (t > 0.49) & (t < 1.51)
    expected = -np.sum((t[rising] - 0.5) / 1.01**2) * (-0.04 + 0.1)
    assert float(grad.ramp_s[0]) == pytest.approx(expected, rel=1e-3)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in (grad.dv, grad.dp, grad.ramp_s, grad.period_s))
    table = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), attack)
    dv, _ = jax.jit(jax.vmap(lambda s: set_point_offsets(s, time_s, DT, N_GFM)))(table)
    assert dv.shape == (2, 100, N_GFM) and dv.dtype == jnp.float32


def test_a_scenario_for_another_number_of_gfms_is_refused():
    attack = scenarios(gfm_index=[0], dv=[0.01], dp=[0.0], start_s=[0.0], duration_s=[1.0], n_gfm=2).take(0)
    with pytest.raises(ValueError, match="for 2 GFMs, the grid has 3"):
        set_point_offsets(attack, jnp.arange(3) * DT, DT, N_GFM)
    with pytest.raises(ValueError, match="positions among 3 GFMs"):
        scenarios(gfm_index=[3], dv=[0.01], dp=[0.0], start_s=[0.0], duration_s=[1.0])


def test_a_scenario_row_round_trips():
    attack = _random_scenarios(4, seed=3).take(2)
    again = scenario_from_row(scenario_row(attack))
    for key in ATTACK_FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(again, key)), np.asarray(getattr(attack, key)))


def _distribution(**overrides) -> Distribution:
    values = dict(
        seed=11,
        gfm_indices=(0, 1, 2),
        dv_magnitude=(0.02, 0.05),
        dp_magnitude=(0.0, 0.0),
        start_s=(0.5, 1.5),
        duration_s=(3.5, 6.0),
    )
    return Distribution(**(values | overrides))


def test_a_one_gfm_step_distribution_draws_exactly_what_it_drew_before():
    drawn = _distribution().sample(300)
    rng = np.random.default_rng(11)  # the draws of the sampler before attacks had shapes, in their order
    sign = rng.choice([-1.0, 1.0], 300)
    gfm = rng.choice(np.array([0, 1, 2]), 300)
    dv, dp = sign * rng.uniform(0.02, 0.05, 300), sign * rng.uniform(0.0, 0.0, 300)
    start, duration = rng.uniform(0.5, 1.5, 300), rng.uniform(3.5, 6.0, 300)
    rows = np.arange(300)
    assert np.asarray(drawn.attacked).sum(axis=1).tolist() == [1] * 300
    assert np.argmax(np.asarray(drawn.attacked), axis=1).tolist() == gfm.tolist()
    for key, value in (("dv", dv), ("dp", dp), ("start_s", start), ("duration_s", duration)):
        np.testing.assert_array_equal(np.asarray(getattr(drawn, key))[rows, gfm], np.float32(value))
    assert not np.any(np.asarray(drawn.ramp_s)) and not np.any(np.asarray(drawn.period_s))


def test_a_coordinated_distribution_draws_distinct_gfms_with_their_own_timings_signs_and_shapes():
    drawn = _distribution(attacked_gfms=2, shape="ramp", ramp_s=(1.0, 3.0)).sample(400)
    attacked = np.asarray(drawn.attacked)
    assert attacked.sum(axis=1).tolist() == [2] * 400
    assert all(attacked[:, g].sum() > 200 for g in range(3))  # every GFM attacked in about 2/3 of the cases
    start, dv, ramp = (np.asarray(getattr(drawn, k)) for k in ("start_s", "dv", "ramp_s"))
    pairs = [row[mask] for row, mask in zip(start, attacked, strict=True)]
    assert np.mean([abs(a - b) > 0.05 for a, b in pairs]) > 0.8  # own timings
    signs = np.sign([row[mask] for row, mask in zip(dv, attacked, strict=True)])
    assert 0.35 < np.mean(signs[:, 0] != signs[:, 1]) < 0.65  # own signs
    assert np.all((np.abs(dv[attacked]) >= 0.02) & (np.abs(dv[attacked]) <= 0.05))
    assert np.all((ramp[attacked] >= 1.0) & (ramp[attacked] <= 3.0)) and not np.any(ramp[~attacked])
    assert not np.any(dv[~attacked])
    everywhere = _distribution(attacked_gfms=3, shape="oscillating", period_s=(0.4, 1.5)).sample(50)
    assert np.asarray(everywhere.attacked).all()
    period = np.asarray(everywhere.period_s)
    assert period.min() >= 0.4 and period.max() <= 1.5
    np.testing.assert_array_equal(np.asarray(everywhere.first_start_s), np.asarray(everywhere.start_s).min(axis=1))
