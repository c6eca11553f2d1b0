"""evaluate.policy: the recovery rule, the summary and the figures, on a policy trained by the CLI tests."""

from __future__ import annotations

import json
import shutil

import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.env.attacks import scenarios
from jaxmg.env.controllers import integral_controller, no_control
from jaxmg.env.recovery import RECOVERY_STEPS
from jaxmg.grid.case import load_case, network_data_root
from jaxmg.runs import checkpoint as ckpt
from jaxmg.runs.evaluation import recovered, rollouts


def test_recovery_rule_counts_from_ten_steps_after_the_attack(env_and_params):
    env, params = env_and_params
    cases = scenarios(
        gfm_index=[0, 0, 1], dv=[-0.05, -0.05, 0.0], dp=[0.0] * 3, start_s=[1.0, 1.0, 1.0], duration_s=[100.0] * 3
    )
    uncontrolled = rollouts(env, params, cases, *no_control(env))
    controlled = rollouts(env, params, cases, *integral_controller(env, params))
    assert recovered(env, params, uncontrolled, cases).tolist() == [False, False, True]  # no attack: recovered
    assert recovered(env, params, controlled, cases).all()
    # Out of the band right after the attack is allowed: the rule starts 10 steps later.
    ratio = np.asarray(controlled.voltage[0] / params.v_steady)
    first_judged = round(1.0 / env.config.control_interval_s) + RECOVERY_STEPS - 1
    assert np.abs(ratio[:first_judged] - 1).max() > float(params.band)
    assert np.abs(ratio[first_judged:] - 1).max() <= float(params.band)


@pytest.mark.slow
def test_evaluate_writes_summary_and_figures(tmp_path, monkeypatch, env_and_params, capsys, train_args):
    import evaluate.policy as evaluate
    from jaxmg.rl.trainer import make_trainer
    from train.fedsac import main as train_main

    def cached(case, config):  # the session's environment: its model is built once
        return make_trainer(case, config, base=env_and_params)

    monkeypatch.setattr("train.fedsac.make_trainer", cached)
    monkeypatch.setattr("jaxmg.runs.trained.make_trainer", cached)
    policy = tmp_path / "policy"
    assert train_main([*train_args, "--out", str(policy)]) == 0
    assert evaluate.main(["--policy", str(policy), "--cases", "24", "--out", str(tmp_path / "report")]) == 0
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    for side in ("controller", "no_controller"):
        assert 0.0 <= summary[side]["recovery_rate"] <= 1.0
        assert set(summary[side]["reward_per_agent_mean"]) == {"MG1", "MG2", "MG3"}
    assert summary["no_controller"]["mean_abs_action_before_attack"] == 0.0
    for png in ("reward_histogram.png", "bus_voltages.png"):
        assert (tmp_path / "report" / png).stat().st_size > 10_000
    assert "recovered" in capsys.readouterr().out
    assert jnp.isfinite(summary["controller"]["reward_global"]["mean"])


def _tree(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


def test_evaluate_refuses_bad_input_in_one_line_and_writes_nothing(tmp_path, capsys):
    from evaluate.policy import main

    run = tmp_path / "run"
    (run / "checkpoints" / "200").mkdir(parents=True)  # a run's layout; the step folder's content is not read
    (run / "progress.csv").write_text("")
    before = _tree(tmp_path)
    cases = [
        (["--policy", str(run), "--cases", "0"], "--cases"),
        (["--policy", str(run), "--cases", "-1"], "--cases"),
        (["--policy", str(run / "progress.csv")], "not a folder"),
        (["--policy", str(tmp_path)], "not a training run"),
        (["--policy", str(run / "checkpoints")], "not a training run"),
        (["--policy", str(run / "checkpoints" / "200")], "not a training run"),
        (["--policy", str(run), "--out", "/proc/jaxmg_x"], "--out /proc/jaxmg_x: cannot create the folder"),
        (["--policy", str(run), "--out", str(run / "progress.csv" / "x")], "cannot create the folder"),
    ]
    for argv, expected in cases:
        assert main(argv) == 2, argv
        line = _one_line_error(capsys)
        assert expected in line and "resum" not in line, line
    assert _tree(tmp_path) == before  # no checkpoints/ or evaluation/ folder appeared anywhere


def _own_case(tmp_path):
    """network_data/ieee123_3mg copied beside its feeder, renamed and edited (lighter loads)."""
    root = tmp_path / "data"
    shutil.copytree(network_data_root() / "ieee123", root / "ieee123")
    shutil.copytree(network_data_root() / "ieee123_3mg", root / "my_case")
    toml = root / "my_case" / "case.toml"
    text = toml.read_text()
    assert 'name = "ieee123_3mg"' in text and "scale = 0.8" in text
    toml.write_text(text.replace('name = "ieee123_3mg"', 'name = "my_case"').replace("scale = 0.8", "scale = 0.78", 1))
    return root / "my_case"


def test_a_run_records_its_own_case_folder_and_finds_it_again(tmp_path):
    folder = _own_case(tmp_path)
    case = load_case(folder)
    record = ckpt.case_record(case, str(folder))
    assert record["case"] == "my_case" and record["case_folder"] == str(folder.resolve())
    assert ckpt.recorded_case(record, tmp_path).folder == folder
    assert "case_folder" not in ckpt.case_record(load_case("ieee123_3mg"), "ieee123_3mg")  # by name: found by name
    toml = folder / "case.toml"
    toml.write_text(toml.read_text().replace("scale = 0.78", "scale = 0.77", 1))
    with pytest.raises(ckpt.CheckpointError, match="data fingerprint"):
        ckpt.recorded_case(record, tmp_path)
    shutil.rmtree(folder)  # the folder is gone and the name is unknown to the network-data root
    with pytest.raises(ckpt.CheckpointError, match="cannot be loaded"):
        ckpt.recorded_case(record, tmp_path)


@pytest.mark.slow
@pytest.mark.long  # a training, an evaluation and an experiment end to end: over the CI budget in the slow tier
def test_a_users_own_case_trains_evaluates_and_runs_experiments(tmp_path, monkeypatch, capsys):
    import train.experiments as experiments
    from evaluate.policy import main as evaluate_main
    from train.fedsac import main as train_main

    folder = _own_case(tmp_path)
    monkeypatch.chdir(tmp_path)  # evaluation finds the case from the record, not from a relative path
    policy = tmp_path / "policy"
    tiny = ["--n-envs", "4", "--total-steps", "80", "--random-steps", "40", "--batch-size", "16", "--quiet"]
    assert train_main([*tiny, "--case", str(folder), "--out", str(policy)]) == 0
    assert evaluate_main(["--policy", str(policy), "--cases", "4"]) == 0
    summary = json.loads((policy / "evaluation" / "summary.json").read_text())
    assert summary["cases"] == 4 and 0.0 <= summary["controller"]["recovery_rate"] <= 1.0
    argv = ["paper", "--case", str(folder), "--seeds", "1", "--n-envs", "4", "--total-steps", "160"]
    assert experiments.main([*argv, "--cases", "2", "--chunk", "20", "--out", str(tmp_path / "paper")]) == 0
    assert (tmp_path / "paper" / "final.csv").is_file()


def test_a_coordinated_attack_is_judged_from_its_first_attack_instant(env_and_params):
    from jaxmg.env.attacks import per_gfm
    from jaxmg.env.rollout import Trajectory

    env, params = env_and_params
    attack = per_gfm(
        attacked=[[True, True, False]], dv=[[0.01, -0.05, 0.0]], dp=0.0, start_s=[[0.2, 2.0, 0.0]], duration_s=9.0
    )
    assert np.asarray(attack.first_start_s).tolist() == pytest.approx([0.2])
    steps = env.config.episode_steps
    voltage = np.broadcast_to(np.asarray(params.v_steady), (1, steps, *params.v_steady.shape)).copy()
    voltage[0, 14] *= 1.02  # out of the band at 1.5 s only: 13 steps after the first attack, before the second's 10
    trajectory = Trajectory(
        obs=None,
        action=None,
        reward=None,
        voltage=jnp.asarray(voltage),
        frequency=jnp.ones((1, steps, 3)),
        attacked=None,
        converged=jnp.ones((1, steps), bool),
    )
    assert recovered(env, params, trajectory, attack).tolist() == [False]
    later = attack.replace(start_s=jnp.asarray([[0.6, 2.0, 0.0]]))  # judged from 1.6 s: 1.5 s no longer counts
    assert recovered(env, params, trajectory, later).tolist() == [True]
    one = np.broadcast_to(np.asarray(params.v_steady), voltage.shape).copy()
    one[0, 14, 0] *= 1.02  # only the first owner's buses out of the band
    only_first = trajectory.replace(voltage=jnp.asarray(one))
    assert recovered(env, params, only_first, attack).tolist() == [False]
    assert recovered(env, params, only_first, attack, agents=range(1, env.n_agents)).tolist() == [True]
    assert recovered(env, params, only_first, attack, agents=[0]).tolist() == [False]
    # The frequency criterion also needs every GFM's frequency inside the case's band (15 mHz around 60 Hz).
    off = trajectory.replace(frequency=jnp.ones((1, steps, 3)).at[0, 30, 2].set(1.0 + 0.02 / 60))
    assert recovered(env, params, off, later, "voltage_and_frequency", 60.0).tolist() == [False]
    assert recovered(env, params, off, later, "voltage").tolist() == [True]
    near = trajectory.replace(frequency=jnp.ones((1, steps, 3)).at[0, 30, 2].set(1.0 + 0.01 / 60))
    assert recovered(env, params, near, later, "voltage_and_frequency", 60.0).tolist() == [True]
