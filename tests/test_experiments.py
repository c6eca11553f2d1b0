"""train.experiments paper: every (mode, seed) is trained, evaluated, logged and drawn."""

from __future__ import annotations

import csv

import pytest


@pytest.mark.slow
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
