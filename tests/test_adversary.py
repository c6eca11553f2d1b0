"""Searched attacks: the environment applies free attack sequences by the attack rule's own timing, the search
stays inside its budget, and it finds what random attacks of the same budget do not."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

from jaxmg.env.adversary import AttackBudget, attack_search, parse_attack_budget, searched_scenario, summary
from jaxmg.env.attacks import AttackSequences, scenarios
from jaxmg.env.controllers import integral_controller, no_control
from jaxmg.env.environment import make
from jaxmg.env.rollout import run_episode
from jaxmg.errors import DataError
from jaxmg.runs.evaluation import recovered


@pytest.fixture(scope="module")
def absolute_env(islanded_case):
    return make(islanded_case, action_mode="absolute")


def _zeros(env, params):
    return AttackSequences.zeros(
        env.config.episode_steps, params.model.n_gfm, env.n_agents, env.max_inverters_per_agent
    )


@pytest.mark.slow
def test_sequences_of_zeros_change_nothing_and_a_constant_sequence_is_the_bias_attack(absolute_env):
    env, params = absolute_env
    controller = integral_controller(env, params, gain=0.4)
    bias = scenarios(gfm_index=[1], dv=[-0.04], dp=[0.0], start_s=[1.0], duration_s=[10.0]).take(0)
    plain = run_episode(env, params, bias, *controller)
    zeros = run_episode(env, params.replace(attack_sequences=_zeros(env, params)), bias, *controller)
    np.testing.assert_array_equal(np.asarray(plain.voltage), np.asarray(zeros.voltage))
    # The same -4 % as a sequence from interval 10 on (the case's own offset set to 0, its window kept).
    sequences = _zeros(env, params)
    sequences = sequences.replace(v_set=sequences.v_set.at[10:, 1].set(-0.04))
    as_sequence = run_episode(
        env, params.replace(attack_sequences=sequences), bias.replace(dv=bias.dv * 0), *controller
    )
    np.testing.assert_allclose(np.asarray(as_sequence.voltage), np.asarray(plain.voltage), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(as_sequence.attacked), np.asarray(plain.attacked))


@pytest.mark.slow
def test_a_sensor_sequence_is_added_to_the_reading_at_the_end_of_its_interval(absolute_env):
    env, params = absolute_env
    attack = scenarios(gfm_index=[0], dv=[0.0], dp=[0.0], start_s=[1.0], duration_s=[10.0]).take(0)
    sequences = _zeros(env, params)
    sequences = sequences.replace(sensor=sequences.sensor.at[4, 2, 1, 0].set(0.003))
    plain = run_episode(env, params, attack, *no_control(env))
    false = run_episode(env, params.replace(attack_sequences=sequences), attack, *no_control(env))
    difference = np.asarray(false.obs - plain.obs)  # obs[k] is the reading taken at the end of interval k - 1
    assert np.count_nonzero(difference) == 1
    assert difference[5, 2, 1 * 3 + 0] == pytest.approx(0.003, abs=1e-7)
    np.testing.assert_array_equal(np.asarray(false.voltage), np.asarray(plain.voltage))  # no controller reads it


@pytest.mark.slow
def test_the_worst_attack_found_stays_inside_its_budget_and_window(absolute_env):
    env, params = absolute_env
    budget = AttackBudget(v_set_pu=0.03, sensor_pu=0.002, rate_pu_per_s=0.1)
    attack = scenarios(gfm_index=[2], dv=[0.03], dp=[0.0], start_s=[1.0], duration_s=[2.0])
    controller = integral_controller(env, params, gain=0.4)
    search = jax.jit(jax.vmap(lambda s, k: attack_search(env, params, s, *controller, budget, k, steps=3, restarts=2)))
    result = search(attack, jax.random.split(jax.random.key(0), 1))
    v_set = np.asarray(result.sequences.v_set[0])
    sensor = np.asarray(result.sequences.sensor[0])
    interval = env.config.control_interval_s
    assert np.abs(v_set).max() <= 0.03 + 1e-7 and np.abs(v_set).max() > 0.0
    assert np.all(v_set[:, :2] == 0.0)  # only the case's GFM
    assert np.all(v_set[:10] == 0.0) and np.all(v_set[30:] == 0.0)  # only inside its window, 1 s to 3 s
    assert np.abs(np.diff(v_set[10:30, 2])).max() <= 0.1 * interval + 1e-7  # the rate limit
    assert abs(v_set[10, 2]) <= 0.1 * interval + 1e-7  # it starts from 0 as well
    assert np.abs(sensor).max() <= 0.002 + 1e-7 and np.all(sensor[:10] == 0.0)  # readings after 1 s only
    assert result.random_recovered.shape == (1, 2)
    # Coordinated, the same budget reaches the two other GFMs too, over the case's window only.
    coordinated = budget.replace(coordinated=True)
    search = jax.jit(
        jax.vmap(lambda s, k: attack_search(env, params, s, *controller, coordinated, k, steps=3, restarts=2))
    )
    v_set = np.asarray(search(attack, jax.random.split(jax.random.key(0), 1)).sequences.v_set[0])
    assert np.all(np.abs(v_set[10:30]).max(axis=0) > 0.0) and np.abs(v_set).max() <= 0.03 + 1e-7
    assert np.all(v_set[:10] == 0.0) and np.all(v_set[30:] == 0.0)


def test_a_coordinated_budget_adds_every_other_gfm_over_the_cases_whole_window():
    case = scenarios(gfm_index=[1], dv=[0.04], dp=[0.01], start_s=[1.0], duration_s=[2.0], ramp_s=[0.5]).take(0)
    own = searched_scenario(case, AttackBudget(v_set_pu=0.05))
    np.testing.assert_array_equal(np.asarray(own.attacked), np.asarray(case.attacked))
    assert np.all(np.asarray(own.dv) == 0.0) and float(own.dp[1]) == pytest.approx(0.01)  # Pset stays the case's
    every = searched_scenario(case, AttackBudget(v_set_pu=0.05, coordinated=True))
    assert np.all(np.asarray(every.attacked))
    np.testing.assert_allclose(np.asarray(every.start_s), 1.0)
    np.testing.assert_allclose(np.asarray(every.end_s), 3.0)
    assert float(every.ramp_s[1]) == pytest.approx(0.5) and float(every.ramp_s[0]) == 0.0
    assert float(every.first_start_s) == float(case.first_start_s)  # the judged window does not move
    assert "every GFM" in AttackBudget(v_set_pu=0.05, coordinated=True).describe()


@pytest.mark.slow
@pytest.mark.long  # in the long tier, to keep the CI script in budget
def test_a_searched_sensor_attack_breaks_the_integral_controller_where_random_ones_of_its_size_do_not(absolute_env):
    env, params = absolute_env
    # Two shipped-like cases; +-0.8 % of false data on every reading, below the band.
    attack = scenarios(gfm_index=[0, 1], dv=[-0.04, 0.03], dp=[0.0, 0.0], start_s=[1.0, 0.8], duration_s=[10.0, 10.0])
    controller = integral_controller(env, params, gain=0.4)
    budget = AttackBudget(sensor_pu=0.008)
    search = jax.jit(jax.vmap(lambda s, k: attack_search(env, params, s, *controller, budget, k, steps=40, restarts=3)))
    result = search(attack, jax.random.split(jax.random.key(0), 2))
    report = summary(result)
    assert report["random_recovery"] == 1.0 and report["worst_case_failed_solves"] == 0
    assert report["worst_case_recovery"] == 0.0
    # The search's own judgement is the suite's recovery rule.
    np.testing.assert_array_equal(np.asarray(result.recovered), recovered(env, params, result.trajectory, attack))
    # Where it settled: the worst observed phase at the episode's end under the worst attack.
    last = np.abs(np.asarray(result.trajectory.voltage)[:, -1] / np.asarray(params.v_steady) - 1.0)
    np.testing.assert_allclose(np.asarray(result.settled), last.reshape(2, -1).max(axis=1), atol=1e-6)
    assert report["worst_case_settled_max_pu"] == pytest.approx(float(np.max(np.asarray(result.settled))))


def test_budgets_are_checked_and_a_bad_table_names_its_field(tmp_path):
    assert AttackBudget(sensor_pu=0.001).rate_pu_per_s == math.inf
    with pytest.raises(ValueError, match="allows nothing"):
        AttackBudget(v_set_pu=0.05, rate_pu_per_s=0.0)
    with pytest.raises(ValueError, match=r"v_set_pu -0\.1"):
        AttackBudget(v_set_pu=-0.1)
    path = tmp_path / "environment.toml"
    assert parse_attack_budget({"v_set_pu": 0.05, "rate_pu_per_s": 0.1}, path).rate_pu_per_s == 0.1
    with pytest.raises(DataError, match=r"field 'attack_budget.sensor_pu', value 'x'"):
        parse_attack_budget({"sensor_pu": "x"}, path)
    with pytest.raises(DataError, match=r"field 'attack_budget.gfms'"):
        parse_attack_budget({"gfms": 2}, path)
    assert parse_attack_budget({"v_set_pu": 0.05, "coordinated": True}, path).coordinated is True
    with pytest.raises(DataError, match=r"field 'attack_budget.coordinated', value 1.*true or false"):
        parse_attack_budget({"v_set_pu": 0.05, "coordinated": 1}, path)
    with pytest.raises(DataError, match="allows nothing"):
        parse_attack_budget({"stealth_steps": 3}, path)


def test_the_attack_cli_refuses_bad_input_in_one_line_before_writing(tmp_path, capsys):
    from evaluate.attack import main

    out = tmp_path / "attack"
    assert main(["--out", str(out)]) == 2
    assert capsys.readouterr().err.strip() == (
        "error: --policy/--controller/--external: name at least one controller to attack"
    )
    assert main(["--controller", "integral", "--budget", "nope", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --budget nope: not one of the case's budgets")
    assert main(["--controller", "integral", "--rates", "0.1,-1", "--out", str(out)]) == 2
    assert "--rates" in capsys.readouterr().err
    assert main(["--controller", "integral", "--coordinated", "--budget", "meter", "--out", str(out)]) == 2
    assert (
        capsys.readouterr().err.strip() == "error: --coordinated: budget meter has no set-point offsets to coordinate"
    )
    assert not out.exists()


def test_the_attack_cli_says_what_it_compiles_before_its_first_search(tmp_path, capsys, monkeypatch):
    from evaluate import attack

    def stop(*args, **kwargs):  # the progress bar of the searches: stop where the first search would start
        raise KeyboardInterrupt

    monkeypatch.setattr(attack, "tqdm", stop)
    argv = ["--controller", "integral", "--controller", "consensus", "--budget", "meter", "--out", str(tmp_path)]
    assert attack.main(argv) == 130
    assert capsys.readouterr().out == (
        "compiling and running 2 attack searches: 1 budget x 2 controllers (each search compiles its program "
        "before it runs)\n"
    )


@pytest.mark.slow
@pytest.mark.long  # over the CI budget in the slow tier: before a release
def test_the_attack_cli_writes_its_report_and_figures(tmp_path):
    import json

    from evaluate.attack import main

    out = tmp_path / "attack"
    argv = ["--controller", "integral", "--budget", "meter", "--cases", "2", "--steps", "2", "--restarts", "2"]
    argv += ["--tolerable-set", "--magnitudes", "0.01,0.02", "--rates", "0.1,inf", "--sensor-magnitudes", "0.001"]
    assert main([*argv, "--oracle-steps", "2", "--out", str(out)]) == 0
    report = json.loads((out / "attack.json").read_text())
    (name,) = report["results"]["meter"]
    figures = report["results"]["meter"][name]
    assert figures["cases"] == 2 and 0.0 <= figures["worst_case_recovery"] <= figures["random_recovery"] + 1e-9
    # The oracle asked about every worst attack the controller did not recover.
    assert figures["oracle_searched"] == round(2 * (1 - figures["worst_case_recovery"]))
    assert 0 <= figures["oracle_recovered"] <= figures["oracle_searched"]
    row = report["tolerable_set"][name]
    assert len(row["v_set_worst_case_recovery"]) == 2 and len(row["v_set_frontier_pu"]) == 2
    for png in ("tolerable_frontier.png", "tolerable_integral.png", "worst_meter_integral.png"):
        assert (out / png).stat().st_size > 1000
    # Every case's worst attack, as the GridLAB-D replay reads it: only the channels the budget opens.
    worst = json.loads((out / "worst_meter_integral.json").read_text())
    assert worst["budget"] == "meter" and worst["controller"] == name and "policy" not in worst
    assert len(worst["attacks"]) == 2 and sum(a["recovered"] for a in worst["attacks"]) == round(
        2 * figures["worst_case_recovery"]
    )
    for entry in worst["attacks"]:
        sensor = np.asarray(entry["sensor"])
        assert "v_set" not in entry and sensor.shape == (40, 3, 3, 3) and np.abs(sensor).max() <= 0.002 + 1e-7
    from jaxmg.errors import UsageError
    from validate.gridlabd.attacks import read_attacks

    with pytest.raises(UsageError, match=r"field 'policy' is missing: found against 'integral"):
        read_attacks(out / "worst_meter_integral.json", tmp_path, 0)
