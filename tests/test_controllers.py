"""The classical baselines: the distributed consensus secondary voltage controller, its communication graph
from the case's tie switches, and the gain tuning on training attacks (``python -m evaluate.tune_baselines``)."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from jaxmg.env.attacks import scenarios
from jaxmg.env.controllers import (
    batch_rollouts,
    consensus_controller,
    help_request_controller,
    integral_controller,
    microgrid_adjacency,
    microgrid_of_node,
    tie_adjacency,
)
from jaxmg.env.rollout import run_episode
from jaxmg.env.training import load_training_distribution
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, load_case

GFM4 = 1  # inverter 4 (MG2's GFM) is the second GFM of the case


@pytest.fixture(scope="module")
def case():
    return load_case(DEFAULT_ISLANDED_CASE)


@pytest.fixture(scope="module")
def adjacency(case, env_and_params):
    return microgrid_adjacency(case, env_and_params[0])


def _attack(gfm_index: int, dv: float, start: float = 1.0, duration: float = 100.0):
    return scenarios(gfm_index=[gfm_index], dv=[dv], dp=[0.0], start_s=[start], duration_s=[duration]).take(0)


def _episode(env, params, scenario, policy, carry):
    return jax.jit(lambda s, c: run_episode(env, params, s, policy, c))(scenario, carry)


def test_default_case_graph_is_the_triangle_of_its_three_tie_switches(case, env_and_params, adjacency):
    # case.toml: tie_switches = ["18-135", "60-160", "97-197"]. With them open, node 18 lies in MG1 and 135 in
    # MG2; 60 in MG1 and 160 in MG3; 97 in MG3 and 197 in MG2: every pair of microgrids shares a tie.
    env, _ = env_and_params
    membership = microgrid_of_node(case)
    ends = {tie: tuple(membership[n] for n in tie.split("-")) for tie in case.tie_switches}
    assert ends == {"18-135": (1, 2), "60-160": (1, 3), "97-197": (3, 2)}
    assert env.microgrid_names == ("MG1", "MG2", "MG3")
    np.testing.assert_array_equal(adjacency, [[0, 1, 1], [1, 0, 1], [1, 1, 0]])


def test_tie_adjacency_is_symmetric_and_skips_ties_inside_one_microgrid():
    membership = {"a": 1, "b": 2, "c": 2, "d": 3}
    got = tie_adjacency((("a", "b"), ("b", "c"), ("c", "d"), ("x", "a")), membership, (1, 2, 3))
    np.testing.assert_array_equal(got, [[0, 1, 0], [1, 0, 1], [0, 1, 0]])  # a path: MG1 - MG2 - MG3


def test_consensus_gain_zero_is_the_integral_controller_bit_for_bit(env_and_params, adjacency):
    env, params = env_and_params
    scenario = _attack(GFM4, -0.05)
    integral = _episode(env, params, scenario, *integral_controller(env, params, gain=0.8))
    consensus = _episode(
        env, params, scenario, *consensus_controller(env, params, adjacency, error_gain=0.8, consensus_gain=0.0)
    )
    for name in ("action", "reward", "voltage", "obs"):
        np.testing.assert_array_equal(np.asarray(getattr(consensus, name)), np.asarray(getattr(integral, name)))
    assert np.abs(np.asarray(integral.action)).max() > 0.5  # the attack was corrected: not a trivial equality


def test_consensus_controller_restores_the_band_after_a_5pct_attack_on_gfm4(env_and_params, adjacency):
    env, params = env_and_params
    policy, carry = consensus_controller(env, params, adjacency, error_gain=0.8, consensus_gain=0.1)
    trajectory = _episode(env, params, _attack(GFM4, -0.05), policy, carry)
    ratio = np.asarray(trajectory.voltage / params.v_steady)[-1]  # (agents, inverters, 3) at the episode's end
    deviation = np.abs(ratio - 1.0)[env.inverter_mask]
    print(f"-5 % on GFM 4, consensus control: max |V/V_ss - 1| at the end {deviation.max():.4f}")
    assert deviation.max() <= float(params.band)
    # The neighbours share the correction burden: they raise their own Vset, and GFM 4 needs less than alone.
    action = np.asarray(trajectory.action)[-1]
    alone = np.asarray(_episode(env, params, _attack(GFM4, -0.05), *integral_controller(env, params)).action)[-1]
    print(f"final corrections: consensus {action}, integral {alone}")
    assert np.all(action[[0, 2]] > 0.1) and action[GFM4] > action[[0, 2]].max()
    assert action[GFM4] < 0.75 * alone[GFM4]


def test_until_an_owner_reaches_its_limit_help_requests_are_the_integral_controller(env_and_params, adjacency):
    env, params = env_and_params
    scenario = _attack(GFM4, -0.05)  # within MG2's authority: nobody asks
    integral = _episode(env, params, scenario, *integral_controller(env, params, gain=0.8))
    helped = _episode(env, params, scenario, *help_request_controller(env, params, adjacency, error_gain=0.8))
    for name in ("action", "reward", "voltage", "obs"):
        np.testing.assert_allclose(np.asarray(getattr(helped, name)), np.asarray(getattr(integral, name)), atol=1e-7)
    assert np.abs(np.asarray(integral.action)).max() > 0.5  # the attack was corrected: not a trivial equality


def test_an_owner_at_its_limit_is_helped_by_its_neighbours_with_its_remaining_error(env_and_params, adjacency):
    env, params = env_and_params
    policy, carry = help_request_controller(env, params, adjacency, error_gain=0.8, help_gain=0.4)
    own, _ = carry
    scale, dtype = float(params.v_correction_scale), own[0].dtype
    obs = np.ones((env.n_agents, env.observation_size), dtype)  # every reading at its steady state: no error
    requests = np.array([0.0, 0.02, 0.0], dtype)  # MG2 asks: its GFM bus 2 % low with its correction at +1
    correction, (_, asked) = policy(obs, ((own[0].at[GFM4].set(1.0), *own[1:]), requests))
    np.testing.assert_allclose(np.asarray(correction), [0.4 * 0.02 / scale, 1.0, 0.4 * 0.02 / scale], rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(asked), 0.0)  # at its limit with no error left: nothing to ask
    low = obs.copy()
    low[GFM4, env.gfm_observation_slice] = 0.98
    _, (_, asked) = policy(low, ((own[0].at[GFM4].set(1.0), *own[1:]), np.zeros_like(requests)))
    np.testing.assert_allclose(np.asarray(asked), [0.0, 0.02, 0.0], atol=1e-6)
    far = _attack(2, -0.14)  # beyond MG3's authority: the integral controller alone leaves it out of the band
    ends = {}
    for name, (p, c) in {
        "integral": integral_controller(env, params, gain=0.8),
        "help": help_request_controller(env, params, adjacency, error_gain=0.8, help_gain=0.4),
    }.items():
        ratio = np.asarray(_episode(env, params, far, p, c).voltage / params.v_steady)[-1]
        ends[name] = np.abs(ratio - 1.0)[env.inverter_mask].max()
    assert ends["integral"] > float(params.band) >= ends["help"]


@pytest.mark.slow  # in the slow tier to keep the README's test command in its budget
def test_consensus_pulls_back_a_microgrid_whose_own_sensor_is_spoofed(env_and_params, adjacency):
    # No attack on the grid, but MG1's owner reads its GFM bus 2 % high. The local integrals fight: MG1 winds
    # its correction to the limit (-1) and its neighbours push back (a circulating reactive flow through the
    # ties); with consensus the neighbours pull MG1's correction back, and nobody runs to a limit.
    env, params = env_and_params
    no_attack = _attack(0, 0.0, start=1e3)

    def spoofed(policy):
        def wrapped(obs, carry):
            return policy(obs.at[0, env.gfm_observation_slice].add(0.02), carry)

        return wrapped

    end = {}
    for name, (policy, carry) in {
        "integral": integral_controller(env, params, gain=0.8),
        "consensus": consensus_controller(env, params, adjacency, error_gain=0.8, consensus_gain=0.2),
    }.items():
        trajectory = _episode(env, params, no_attack, spoofed(policy), carry)
        deviation = float(np.abs(np.asarray(trajectory.voltage / params.v_steady)[-1] - 1.0)[env.inverter_mask].max())
        end[name] = (np.asarray(trajectory.action)[-1], deviation)
    print(f"under a 2 % spoof of MG1's sensor, final (corrections, max |V/V_ss - 1|): {end}")
    (integral, _), (consensus, deviation) = end["integral"], end["consensus"]
    assert integral[0] == -1.0, "the local integral of a spoofed error runs to its limit"
    assert abs(consensus[0]) < 0.5 and np.abs(consensus).sum() < 0.5 * np.abs(integral).sum()
    assert deviation <= float(params.band)


@pytest.mark.slow  # in the slow tier to keep the README's test command in its budget
def test_batch_rollouts_matches_single_rollouts(env_and_params, adjacency):
    env, params = env_and_params
    table = scenarios(gfm_index=[0, GFM4], dv=[0.04, -0.05], dp=[0.0, 0.0], start_s=[0.6, 1.0], duration_s=[9, 9])
    gains = np.array([[0.8, 0.0], [0.4, 0.1]])

    def make_policy(row):
        return consensus_controller(env, params, adjacency, error_gain=row[0], consensus_gain=row[1])

    batch = batch_rollouts(env, params, make_policy, gains, table)
    assert batch.action.shape == (2, 2, env.config.episode_steps, env.n_agents)
    policy, carry = consensus_controller(env, params, adjacency, error_gain=0.4, consensus_gain=0.1)
    single = _episode(env, params, table.take(1), policy, carry)
    np.testing.assert_allclose(np.asarray(batch.action[1, 1]), np.asarray(single.action), atol=1e-5)


def test_tune_baselines_says_what_it_compiles_and_prints_a_line_per_grid_searched(monkeypatch, capsys, env_and_params):
    from evaluate import tune_baselines

    def scores(env, params, make_policy, gains, parts):  # known scores, nothing compiled
        return [{"validation_score": 0.1 * k, "mean_reward": -1.0, "families": {}} for k in range(len(gains))]

    monkeypatch.setattr(tune_baselines, "score_grid", scores)
    env, params = env_and_params
    tune_baselines.tune(env, params, None, ["a", "b"], (0.4, 0.8), (0.4,), (0.0, 0.1, 0.2), (0.0, 0.008))
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == (
        "compiling and running the grids: 2 alarm levels x (2 integral gains, 3 consensus gain pairs) on 2 "
        "validation parts (each grid compiles its program first)"
    )
    assert [line.split(" (")[0] for line in lines[1:]] == [
        "[1/4] integral at alarm 0: best validation score 0.100",
        "[2/4] consensus at alarm 0: best validation score 0.200",
        "[3/4] integral at alarm 0.008: best validation score 0.100",
        "[4/4] consensus at alarm 0.008: best validation score 0.200",
    ]


@pytest.mark.slow  # 150 s on 2 cores: one compiled grid per part, controller and alarm level
@pytest.mark.long  # out of CI's slow tier to keep the CI script in budget; `pytest -m long` runs it
def test_tune_baselines_writes_the_chosen_gains_of_a_tiny_grid(tmp_path, monkeypatch, env_and_params, capsys, case):
    from evaluate import tune_baselines
    from evaluate.draws import BENIGN
    from evaluate.selection import validation_table

    monkeypatch.setattr(tune_baselines, "make", lambda case: env_and_params)
    out = tmp_path / "tuned"
    argv = ["--cases", "2", "--integral-gains", "0.4,0.8", "--error-gains", "0.4,0.8", "--consensus-gains", "0,0.1"]
    argv += ["--arming-levels", "0,0.008"]
    assert tune_baselines.main([*argv, "--out", str(out)]) == 0
    report = json.loads((out / "baselines.json").read_text())
    env, params = env_and_params
    families = [f.name for f in load_training_distribution(case, env.config).families] + [BENIGN]
    assert report["tuning_set"]["families"] == families and report["tuning_set"]["cases_per_family"] == 2
    assert len(report["integral"]["grid"]) == 4 and len(report["consensus"]["grid"]) == 8
    assert report["integral"]["gain"] in (0.4, 0.8) and report["integral"]["arming_level"] in (0.0, 0.008)
    assert (report["consensus"]["error_gain"], report["consensus"]["consensus_gain"]) in {
        (e, c) for e in (0.4, 0.8) for c in (0.0, 0.1)
    }
    chosen = report["consensus"]["training_score"]
    assert all(
        (row["validation_score"], row["mean_reward"]) <= (chosen["validation_score"], chosen["mean_reward"])
        for row in report["consensus"]["grid"]
    )
    # A grid point, rolled out with the others in one vmap, scores what evaluate.selection gives it alone, to the
    # float32 rounding of the batched network solves (they sum in another order), which an episode's reward
    # accumulates over its steps.
    armed_env = env.with_arming_level(0.008)
    for level, point_env in ((0.0, env), (0.008, armed_env)):
        controller = (point_env, params, integral_controller(point_env, params, gain=0.8))
        alone = validation_table(case, {"k": controller}, cases=2)
        point = next(row for row in report["integral"]["grid"] if (row["gain"], row["arming_level"]) == (0.8, level))
        for family in families:
            for key, value in alone[family]["k"].items():
                assert point["families"][family][key] == pytest.approx(value, rel=1e-4, abs=1e-6), (family, key)
    assert report["adjacency"]["matrix"] == [[0, 1, 1], [1, 0, 1], [1, 1, 0]]
    assert "wrote" in capsys.readouterr().out


@pytest.mark.parametrize("bad", ["", "0.4,", "a", "nan", "-0.1", "0.4,inf"])
def test_tune_baselines_refuses_a_bad_gain_list(tmp_path, capsys, bad):
    from evaluate import tune_baselines

    assert tune_baselines.main(["--error-gains", bad, "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err.count("\n") == 1
