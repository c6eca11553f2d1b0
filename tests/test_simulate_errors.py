"""``jaxmg.env.simulate`` refuses attack values that cannot be simulated, and never scores a failed episode."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import jaxmg.env.simulate as simulate


@pytest.mark.parametrize(
    ("attack", "message"),
    [
        ("dv=nan", "--attack: dv=nan: must be a finite number"),
        ("gfm=1,dv=nan,t=1", "--attack: dv=nan: must be a finite number"),
        ("gfm=1,dv=-0.05,t=inf", "--attack: t=inf: must be a finite number"),
        ("gfm=1,dv=-0.05,t=1,dp=-inf", "--attack: dp=-inf: must be a finite number"),
        ("gfm=1,dv=-0.05,t=1,duration=nan", "--attack: duration=nan: must be a finite number"),
        ("gfm=1,dv=-0.05,t=-1", "--attack: t=-1: must not be negative"),
        ("gfm=1,dv=-0.05,t=1,duration=-2", "--attack: duration=-2: must not be negative"),
        ("gfm=1,dv=big,t=1", "--attack: dv=big: must be a number"),
        ("gfm=one,dv=0.01,t=1", "--attack: gfm=one: must be an inverter number"),
    ],
)
def test_an_attack_value_that_cannot_be_simulated_is_refused_in_one_line(
    capsys, monkeypatch, env_and_params, attack, message
):
    monkeypatch.setattr(simulate, "make", lambda case: env_and_params)
    assert simulate.main(["--attack", attack]) == 2
    captured = capsys.readouterr()
    assert captured.err == f"error: {message}\n"
    assert captured.out == ""


def test_an_episode_whose_solves_fail_is_reported_as_failed_not_scored(capsys, monkeypatch, env_and_params):
    env, params = env_and_params
    # A negative tolerance no residual meets: every solve of the episode reports non-convergence, and the
    # voltages it keeps (the last valid ones, the steady state) would score a perfect 0.
    info = dataclasses.replace(params.model.info, solve_tol=-1.0)
    failing = params.replace(model=params.model.replace(info=info))
    monkeypatch.setattr(simulate, "make", lambda case: (env, failing))
    assert simulate.main(["--attack", "gfm=1,dv=-0.05,t=1.0"]) == 1
    captured = capsys.readouterr()
    assert "episode return" not in captured.out
    assert "episode failed" in captured.out and "failed" in captured.out.splitlines()[2]
    assert captured.err.startswith("error: episode failed: the network solve did not converge in 40 of 40 steps")
    assert len(captured.err.splitlines()) == 1


def test_a_coordinated_attack_is_one_attack_flag_per_gfm_and_a_gfm_attacked_twice_is_refused(
    capsys, monkeypatch, env_and_params
):
    monkeypatch.setattr(simulate, "make", lambda case: env_and_params)
    two = ["--attack", "gfm=1,dv=-0.03,t=0.8", "--attack", "gfm=7,dv=0.04,t=1.2,ramp=1.5,duration=2"]
    assert simulate.main(two) == 0
    out = capsys.readouterr().out
    assert (
        "GFM 1: Vset -0.0300 pu, Pset +0.0000 pu from 0.80 s to the end; "
        "GFM 7: Vset +0.0400 pu, Pset +0.0000 pu from 1.20 s to 3.20 s, ramp 1.50 s" in out
    )
    scenario = simulate.parse_attack(two[1::2], (1, 4, 7))
    assert np.asarray(scenario.attacked).tolist() == [True, False, True]
    assert np.asarray(scenario.ramp_s).tolist() == pytest.approx([0.0, 0.0, 1.5])
    assert simulate.main(["--attack", "gfm=1,dv=-0.03,t=0.8", "--attack", "gfm=1,dv=0.01,t=1"]) == 2
    assert capsys.readouterr().err == "error: --attack: gfm=1 is attacked twice; give each GFM one --attack\n"
    assert simulate.main(["--attack", "gfm=1,dv=-0.03,t=0.8,period=-1"]) == 2
    assert capsys.readouterr().err == "error: --attack: period=-1: must not be negative\n"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["--attack", "gfm=1,dv=-0.05,t=1e9"],
            "--attack gfm=1,dv=-0.05,t=1e9: starts at or after the episode's end at 4 s, so it would never act",
        ),
        (
            ["--attack", "gfm=1,dv=-0.05,t=1", "--attack", "gfm=4,dv=0.01,t=4"],
            "--attack gfm=4,dv=0.01,t=4: starts at or after the episode's end at 4 s, so it would never act",
        ),
        (
            ["--attack", "gfm=1,dv=-0.05,t=1,duration=0"],
            "--attack: duration=0: must be positive (an attack of no duration never acts)",
        ),
        (
            ["--attack", "gfm=1,dv=-0.05,t=1", "--seed", "3"],
            "--seed 3: draws a test case, and --attack gives the attack: give one of the two",
        ),
        (
            ["--attack", "gfm=1,dv=-0.05,t=1", "--plot", "/proc/x.png"],
            "--plot /proc/x.png: cannot write a file in /proc (No such file or directory)",
        ),
    ],
)
def test_a_flag_the_episode_would_ignore_or_a_plot_it_cannot_write_is_refused_before_the_episode(
    capsys, monkeypatch, env_and_params, argv, message
):
    monkeypatch.setattr(simulate, "make", lambda case: env_and_params)
    monkeypatch.setattr(simulate, "run_episode", lambda *a: pytest.fail("the episode ran"))
    assert simulate.main(argv) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith(f"error: {message}") and len(captured.err.splitlines()) == 1
    assert captured.out == ""
