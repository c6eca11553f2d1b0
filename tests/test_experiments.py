"""train.experiments paper: every (mode, seed) is trained, evaluated, logged and drawn."""

from __future__ import annotations

import csv

import pytest


@pytest.mark.slow
@pytest.mark.long  # out of CI's slow tier to keep the CI script in budget; `pytest -m long` runs it
def test_paper_experiment_writes_curves_finals_and_figures(tmp_path, monkeypatch, env_and_params):
    import train.experiments as experiments

    monkeypatch.setattr(experiments, "make", lambda case: env_and_params)
    out = tmp_path / "paper"
    args = ["paper", "--seeds", "2", "--n-envs", "4", "--total-steps", "400", "--cases", "6", "--chunk", "20"]
    assert experiments.main([*args, "--out", str(out)]) == 0
    with (out / "final.csv").open() as handle:
        finals = list(csv.DictReader(handle))
    assert [(r["mode"], r["seed"]) for r in finals] == [
        ("fed", "0"),
        ("fed", "1"),
        ("decentralized", "0"),
        ("decentralized", "1"),
    ]
    assert {"final_return_MG1", "final_return_MG3", "recovery_rate"} <= set(finals[0])
    with (out / "curves.csv").open() as handle:
        curves = list(csv.DictReader(handle))
    assert set(curves[0]) == {"mode", "seed", "iteration", "env_steps", "return_MG1", "return_MG2", "return_MG3"}
    for png in ("fig2a_fedsac_seeds.png", "fig2b_fed_vs_decentralized.png"):
        assert (out / png).stat().st_size > 10_000


@pytest.mark.parametrize(
    "flags", [["--seeds", "0"], ["--cases", "-1"], ["--chunk", "0"], ["--n-envs", "8", "--total-steps", "4"]]
)
def test_a_bad_flag_gets_one_line(flags, tmp_path, capsys):
    import train.experiments as experiments

    assert experiments.main(["paper", *flags, "--out", str(tmp_path / "paper")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"error: argument {flags[0]}" if len(flags) == 2 else "error: --")
    assert "Traceback" not in err and not (tmp_path / "paper").exists()


def test_a_run_too_short_for_one_episode_is_refused(tmp_path, monkeypatch, capsys, env_and_params):
    import train.experiments as experiments

    monkeypatch.setattr(experiments, "make", lambda case: env_and_params)
    assert experiments.main(["paper", "--n-envs", "4", "--total-steps", "80", "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --total-steps 80:") and "need at least 160" in err and err.count("\n") == 1


def test_the_median_interval_is_the_binomial_order_statistic_interval():
    from train.seeds import median_interval

    ten = median_interval([9, 1, 8, 2, 7, 3, 6, 4, 5, 10])
    # n = 10: [x_(2), x_(9)], coverage 1 - 2 (1 + 10) / 1024 = 97.9 % (k = 3 would give 89.1 %).
    assert ten == {"n": 10, "median": 5.5, "low": 2.0, "high": 9.0, "coverage": 1 - 22 / 1024, "full_range": False}
    eight = median_interval([float(v) for v in range(8)])  # n = 8: [x_(2), x_(7)] covers only 93.0 %
    assert (eight["low"], eight["high"], eight["full_range"]) == (0.0, 7.0, True)
    assert eight["coverage"] == 1 - 2 / 256
    five = median_interval([0.2, 0.1, float("nan"), 0.5, 0.4, 0.3, None])  # NaN and None are dropped
    assert five["n"] == 5 and five["median"] == 0.3 and five["coverage"] == 1 - 2 / 32 and five["full_range"]
    twenty = median_interval(list(range(20)))
    assert (twenty["low"], twenty["high"]) == (5.0, 14.0) and twenty["coverage"] >= 0.95
    assert median_interval([])["median"] is None


def test_the_seeds_command_forwards_train_fedsac_flags_into_each_methods_config(tmp_path):
    import train.experiments as experiments

    argv = ["seeds", "--methods", "decentralized,centralized", "--n-envs", "16", "--total-steps", "3200"]
    args = experiments.parse_args([*argv, "--buffer-size", "1000", "--batch-size", "32", "--out", str(tmp_path / "s")])
    assert args.seeds == 10 and list(args.configs) == ["decentralized", "centralized"]
    dec, cen = args.configs["decentralized"], args.configs["centralized"]
    assert (dec.learners, dec.aggregator, dec.twin_fraction) == ("per_agent", "none", 1.0)
    assert cen.learners == "central" and cen.n_envs == 16 and cen.total_env_steps == 3200
    assert cen.buffer_size == 1000 and cen.sac.batch_size == 32
    assert not (tmp_path / "s").exists()
    # Every train.fedsac flag but those naming one run or a method is accepted.
    from train.fedsac import build_parser
    from train.seeds import NOT_FORWARDED

    seeds_parser = experiments.build_parser()._subparsers._group_actions[0].choices["seeds"]
    options = {s for a in seeds_parser._actions for s in a.option_strings}
    for action in build_parser()._actions:
        assert set(action.option_strings) <= options or action.dest in NOT_FORWARDED


@pytest.mark.parametrize(
    ("flags", "start"),
    [
        (["--methods", "fed,nope"], "error: argument --methods: 'nope' is not one of"),
        (["--methods", "fed,fed"], "error: argument --methods: a method is named twice"),
        (["--seed", "3"], "error: unrecognized arguments: --seed 3"),
        (["--n-envs", "8", "--total-steps", "4"], "error: --total-steps 4: less than one step"),
    ],
)
def test_a_bad_seeds_flag_gets_one_line(flags, start, tmp_path, capsys):
    import train.experiments as experiments

    assert experiments.main(["seeds", *flags, "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(start) and err.count("\n") == 1 and not (tmp_path / "s").exists()


@pytest.mark.slow
@pytest.mark.long
def test_the_seeds_experiment_trains_evaluates_and_draws(tmp_path, monkeypatch, env_and_params):
    import json

    import train.experiments as experiments
    import train.seeds as seeds

    monkeypatch.setattr(seeds, "make", lambda case: env_and_params)
    out = tmp_path / "seeds"
    argv = ["seeds", "--seeds", "2", "--methods", "fed,centralized", "--n-envs", "4", "--total-steps", "200"]
    tiny = ["--random-steps", "80", "--batch-size", "16", "--cases", "2", "--chunk", "25", "--quiet"]
    assert experiments.main([*argv, *tiny, "--out", str(out)]) == 0
    report = json.loads((out / "seeds.json").read_text())
    assert report["seeds"] == [0, 1] and set(report["methods"]) == {"fed", "centralized"}  # JSON keys sorted
    fed = report["methods"]["fed"]
    assert fed["curve"]["env_steps"] == [100, 200] and len(fed["curve"]["return_per_seed"][1]) == 2
    families = set(report["no_control"])
    assert set(fed["per_seed"]) == families and all(len(rows) == 2 for rows in fed["per_seed"].values())
    for family, rows in fed["per_seed"].items():
        summary = fed["summary"]["families"][family]["recovery_rate"]
        rates = sorted(r["recovery_rate"] for r in rows)
        assert summary["median"] == pytest.approx(sum(rates) / 2) and summary["full_range"]
        assert (summary["low"], summary["high"]) == (rates[0], rates[1])
    assert fed["training"]["state_bytes_per_seed"] > 200 * 69 * 4
    assert "| shipped |" in (out / "seeds.md").read_text()
    for png in ("seeds_training_returns.png", "seeds_recovery.png"):
        assert (out / png).stat().st_size > 10_000


@pytest.mark.slow
def test_the_seeds_batched_evaluation_is_the_suites_evaluation_of_each_seed(env_and_params):
    import dataclasses

    from jaxmg.grid.case import load_case
    from jaxmg.rl.seeds import SeedTrainer, seed_keys, select_seed
    from jaxmg.rl.trainer import MODES, TrainConfig, Trainer
    from jaxmg.runs.suite import suite_table
    from jaxmg.runs.trained import policy_fn
    from train.seeds import evaluate_seeds

    env, params = env_and_params
    env = dataclasses.replace(env, config=dataclasses.replace(env.config, test_families=env.config.test_families[:1]))
    trainer = Trainer(env, TrainConfig(**MODES["fed"], n_envs=4, total_env_steps=400))
    states = SeedTrainer(trainer, params).init(seed_keys([0, 1]))  # untrained, different deterministic policies
    case = load_case("ieee123_3mg")
    batched = evaluate_seeds(env, params, case, trainer, (states.agents, states.stats), 2, 3)
    family = env.config.test_families[0].name
    for k in range(2):
        alone = suite_table(env, params, case, {"seed": policy_fn(trainer, select_seed(states, k))}, 3)
        ours, theirs = batched[family][k], alone[family]["seed"]
        assert ours.keys() == theirs.keys() and ours["recovery_rate"] == theirs["recovery_rate"]
        for name, value in theirs.items():
            if isinstance(value, float):
                assert ours[name] == pytest.approx(value, rel=1e-4, abs=1e-6), name
    assert batched[family][0]["mean_reward"] != batched[family][1]["mean_reward"]
