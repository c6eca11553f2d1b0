"""train.evaluate: the recovery rule, the summary and the figures, on a policy trained by the CLI tests."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np

from jaxmg.env.attacks import scenarios
from jaxmg.env.controllers import integral_controller, no_control
from train.evaluate import RECOVERY_STEPS, recovered, rollouts


def test_recovery_rule_counts_from_ten_steps_after_the_attack(env_and_params):
    env, params = env_and_params
    cases = scenarios(
        gfm=[0, 0, 1], dv=[-0.05, -0.05, 0.0], dp=[0.0] * 3, start_s=[1.0, 1.0, 1.0], duration_s=[100.0] * 3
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


def test_evaluate_writes_summary_and_figures(tmp_path, monkeypatch, env_and_params, capsys, train_args):
    import train.evaluate as evaluate
    from train.fedsac import main as train_main

    monkeypatch.setattr("train.fedsac.make", lambda case: env_and_params)
    monkeypatch.setattr(evaluate, "make", lambda case: env_and_params)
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
