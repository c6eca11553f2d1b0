"""The evaluation suite (``python -m evaluate.benchmark``): its figures on rollouts whose answers are known, the
normalised score, and the command end to end on a few cases."""

from __future__ import annotations

import json

import jax
import pytest

from evaluate import benchmark
from jaxmg.env.attacks import scenarios
from jaxmg.env.controllers import integral_controller, no_control
from jaxmg.runs import suite
from jaxmg.runs.evaluation import rollouts


def test_the_score_is_zero_for_no_control_one_for_perfect_and_skips_families_survived_without_control():
    table = {
        "hard": {"no control": {"recovery_rate": 0.2}, "a": {"recovery_rate": 1.0}, "b": {"recovery_rate": 0.6}},
        "easy": {"no control": {"recovery_rate": 1.0}, "a": {"recovery_rate": 1.0}, "b": {"recovery_rate": 0.0}},
    }
    assert suite.normalised_scores(table) == {"no control": 0.0, "a": 1.0, "b": pytest.approx(0.5)}


def test_figures_on_an_attack_without_control_and_with_the_integral_controller(env_and_params):
    env, params = env_and_params
    attack = scenarios(gfm_index=[1, 1], dv=[-0.05, 0.005], dp=[0.0, 0.0], start_s=[1.0, 1.0], duration_s=[10.0, 10.0])
    none = suite.family_metrics(env, params, rollouts(env, params, attack, *no_control(env)), attack, 60.0)
    integral = suite.family_metrics(
        env, params, rollouts(env, params, attack, *integral_controller(env, params)), attack, 60.0
    )
    # Without control the -5 % attack never comes back (outside the band from shortly after 1 s to the end),
    # the +0.5 % one never leaves it.
    assert none["recovery_rate"] == 0.5 and none["never_reenter_rate"] == 0.5
    assert 2.5 <= none["time_outside_band_s"] * 2 <= 3.0
    assert none["steps_to_reenter_band"] == 0.0  # only the small attack re-enters, at once
    assert integral["recovery_rate"] == 1.0 and integral["never_reenter_rate"] == 0.0
    assert integral["time_outside_band_s"] < none["time_outside_band_s"] / 5
    # The mean over the cases of each case's largest deviation: the -5 % attack's lies outside the band and
    # below the attack itself, the +0.5 % one's inside the band.
    assert 0.005 < none["max_abs_dv_pu"] < 0.03 and integral["max_abs_dv_pu"] < none["max_abs_dv_pu"]
    assert none["max_frequency_deviation_hz"] >= 0.0
    assert none["mean_abs_action_before_attack"] == 0.0 and none["converged"]


@pytest.mark.slow
def test_the_suite_writes_its_table_and_heat_map(tmp_path):
    out = tmp_path / "suite"
    families = "shipped,noise_0p5_delay_1,withdrawn,load_step"
    assert benchmark.main(["--cases", "2", "--oracle-steps", "5", "--families", families, "--out", str(out)]) == 0
    report = json.loads((out / "suite.json").read_text())
    assert set(report["benign"]["table"]) == {"load_step"}
    for name, row in report["recoverable"].items():  # the oracle searched exactly the cases nobody recovered
        rows = report["table"][name].values()
        assert row["oracle_searched"] == sum(not any(r["recovered_cases"][k] for r in rows) for k in range(2))
    assert set(report["table"]) == {"shipped", "withdrawn", "noise_0p5_delay_1"}
    for rows in report["table"].values():
        assert "no control" in rows and len(rows) == 3  # no control, integral, consensus
    assert report["normalised_score"]["no control"] in (0.0, None)
    assert (out / "suite.md").read_text().count("\n| ") >= len(report["table"]) + 1
    assert (out / "suite_recovery.png").stat().st_size > 1000
    assert jax.tree_util.tree_leaves(report["families"])


@pytest.mark.parametrize(
    ("families", "message"),
    [
        ("shipped,nope", "error: --families nope: not a family of case ieee123_3mg (it has shipped, "),
        ("load_step", "error: --families load_step: names no test family (only benign ones)"),
        ("shipped,,ramp", "error: argument --families: an empty family in 'shipped,,ramp'"),
    ],
)
def test_unknown_families_are_refused_before_any_work(tmp_path, capsys, families, message):
    assert benchmark.main(["--families", families, "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(message)
    assert not (tmp_path / "s").exists()


def test_bad_baselines_and_policy_are_refused_in_one_line(tmp_path, capsys):
    bad = tmp_path / "baselines.json"
    consensus = {"error_gain": 1, "consensus_gain": 0, "arming_level": 0}
    bad.write_text(json.dumps({"integral": {"gain": -1, "arming_level": 0}, "consensus": consensus}))
    assert benchmark.main(["--baselines", str(bad), "--out", str(tmp_path / "s")]) == 2
    assert capsys.readouterr().err.strip().startswith("error: --baselines")
    high = {"integral": {"gain": 0.4, "arming_level": 0.02}, "consensus": consensus}
    bad.write_text(json.dumps(high))
    assert benchmark.main(["--baselines", str(bad), "--out", str(tmp_path / "s")]) == 2
    assert (
        capsys.readouterr().err.strip() == "error: --baselines: integral.arming_level 0.02 must be below the band 0.01"
    )
    assert benchmark.main(["--policy", str(bad), "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --policy")
    assert not (tmp_path / "s").exists()


def test_a_pset_attack_is_recovered_by_the_voltage_band_but_not_the_frequency_band(env_and_params):
    from jaxmg.env.attacks import TestDistribution as Distribution
    from jaxmg.env.attacks import TestFamily as Family

    env, params = env_and_params
    # +0.2 pu on GFM 4's Pset: the voltages stay inside the band, the frequency settles ~0.04 Hz off nominal.
    attack = scenarios(gfm_index=[1], dv=[0.0], dp=[0.2], start_s=[1.0], duration_s=[10.0])
    none = rollouts(env, params, attack, *no_control(env))
    by_voltage = suite.family_metrics(env, params, none, attack, 60.0)
    by_both = suite.family_metrics(env, params, none, attack, 60.0, "voltage_and_frequency")
    assert by_voltage["recovery_rate"] == 1.0 and by_voltage["time_outside_band_s"] == 0.0
    assert by_both["recovery_rate"] == 0.0 and by_both["never_reenter_rate"] == 1.0
    assert 0.03 < by_both["max_frequency_deviation_hz"] < 0.1
    assert by_both["time_outside_band_s"] > 2.0  # out of the frequency band from shortly after 1 s to the end
    pset = Family(
        "pset", Distribution(1, (0,), (0.0, 0.0), (0.1, 0.3), (0.5, 1.5), (3.5, 6.0)), 4, (), "voltage_and_frequency"
    )
    assert suite.out_of_vset_reach(pset)
    assert not suite.out_of_vset_reach(Family("v", pset.attacks, 4, ()))
    table = {
        "hard": {"no control": {"recovery_rate": 0.2}, "a": {"recovery_rate": 1.0}},
        "pset": {"no control": {"recovery_rate": 0.0}, "a": {"recovery_rate": 0.0}},
    }
    assert suite.normalised_scores(table, skip=["pset"]) == {"no control": 0.0, "a": 1.0}
    assert suite.normalised_scores(table)["a"] == 0.5
    rows = {"shipped": {"no control": by_voltage, "a": by_voltage}, "pset": {"no control": by_both, "a": by_both}}
    text = benchmark.markdown(rows, {"no control": None, "a": None}, "case", ["pset"])
    assert "Out of every Vset-only controller's reach" in text and text.rstrip().endswith("pset.")


def test_a_case_given_beside_a_policy_is_refused_unless_it_is_the_runs_own(tmp_path, capsys, monkeypatch):
    from evaluate import attack, selection
    from jaxmg.grid.case import load_case, network_data_root
    from jaxmg.runs import checkpoint as ckpt

    # A run folder as its record says (no training): trained on the default case, found by name.
    run = tmp_path / "run"
    monkeypatch.setattr(ckpt, "check_run_folder", lambda folder, flag=None: folder)
    monkeypatch.setattr(ckpt, "latest_record", lambda folder, note=None: (100, {"case": "ieee123_3mg"}))
    monkeypatch.setattr(ckpt, "recorded_case", lambda record, folder: load_case(record["case"]))
    for command in (benchmark, attack, selection):
        for case in ("-1", "ieee123"):
            assert command.main(["--policy", str(run), "--case", case, "--out", str(tmp_path / "o")]) == 2
            assert capsys.readouterr().err == (
                f"error: --case {case}: not the case of --policy {run}, which was trained on ieee123_3mg; "
                "a run is evaluated on its own case: leave --case out\n"
            )
        for own in ("ieee123_3mg", str(network_data_root() / "ieee123_3mg")):
            args = command.parse_args(["--policy", str(run), "--case", own, "--out", str(tmp_path / "o")])
            assert args.case == own
    assert benchmark.parse_args(["--out", str(tmp_path / "o")]).case is None  # the default case, resolved later
    assert not (tmp_path / "o").exists()


def test_a_skipped_oracle_is_reported_as_skipped_and_every_controller_and_family_done_is_a_line(
    tmp_path, capsys, monkeypatch
):
    """The suite's rollouts replaced by known figures (nothing compiled): two controllers recover the first of
    two cases, none the second, and the oracle is skipped."""

    def figures(env, params, case, controllers, cases, families):
        row = {"recovery_rate": 0.5, "time_outside_band_s": 1.0, "steps_to_reenter_band": 2.0, "mean_reward": -1.0}
        return {families[0].name: {name: row | {"recovered_cases": [True, False]} for name in controllers}}

    monkeypatch.setattr(benchmark, "suite_table", figures)
    monkeypatch.setattr(benchmark, "plot_heatmap", lambda table, path, title: None)
    out = tmp_path / "suite"
    argv = ["--cases", "2", "--oracle-steps", "0", "--families", "shipped,withdrawn", "--out", str(out)]
    assert benchmark.main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == (
        "compiling and running the suite: 2 families x 3 controllers (the first family of each controller compiles "
        "its programs)"
    )
    progress = lines[1:7]  # one per controller and family, in that order
    assert all(line.startswith(f"[{k}/6] ") and ": recovered 50.0% (" in line for k, line in enumerate(progress, 1))
    assert [line.split(" on ")[1].split(":")[0] for line in progress] == ["shipped", "withdrawn"] * 3
    skipped = "recoverable: not known, the oracle was skipped (--oracle-steps 0); a controller recovered 50.0%"
    assert f"shipped: {skipped}" in lines and f"withdrawn: {skipped}" in lines
    assert not any("oracle recovered" in line for line in lines)
    report = json.loads((out / "suite.json").read_text())
    assert report["oracle"] == "skipped"
    assert report["recoverable"]["shipped"] == {
        "oracle": "skipped",
        "recoverable_rate": None,
        "recovered_by_a_controller_rate": 0.5,
        "oracle_searched": 0,
        "oracle_recovered": None,
        "recovery_of_recoverable": dict.fromkeys(report["table"]["shipped"]),
    }
    text = (out / "suite.md").read_text()
    assert "| shipped | not searched (50.0% by a controller, the oracle skipped) |" in text
    assert "The clairvoyant oracle was skipped (--oracle-steps 0)" in text


def test_tuned_integral_gains_bring_the_plain_integral_controller_beside_them(islanded_case, env_and_params):
    from evaluate.attack import chosen_baselines
    from jaxmg.runs.baselines import DEFAULT_GAINS, baseline_controllers

    env, params = env_and_params
    default = list(baseline_controllers(islanded_case, env, params, DEFAULT_GAINS))
    assert default == ["no control", "integral (k 0.8)", "consensus (k 0.8, c 0.1)"]
    tuned_gains = {**DEFAULT_GAINS, "integral": {"gain": 0.4, "arming_level": 0.006}}
    tuned = baseline_controllers(islanded_case, env, params, tuned_gains)
    names = list(tuned)
    assert names[1:3] == ["integral (k 0.4, alarm 0.60%)", "plain integral (k 0.8)"]
    assert tuned["plain integral (k 0.8)"][0].config.arming_level == 0.0  # always armed
    # evaluate.attack: --controller integral attacks both; without tuned gains they are one controller.
    assert chosen_baselines(names, ["integral"]) == names[1:3]
    assert chosen_baselines(names, ["plain-integral", "consensus"]) == [names[2], names[3]]
    assert chosen_baselines(default, ["integral", "plain-integral"]) == ["integral (k 0.8)"]
