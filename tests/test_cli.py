"""The command-line entry points: help, output format, error reporting."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys

import pytest
from entry_points import COMMANDS, PARSER_MODULES, PROGRAMS, SOURCES

from jaxmg import cli
from jaxmg.grid.powerflow.__main__ import main as powerflow_main

EXPERIMENTS = ("paper", "seeds")
GRIDLABD_REPORTS = ("replay", "suite", "attacks", "fidelity")

# Runs each command line as ``python -m`` would (runpy, as ``__main__``), one after the other in one interpreter:
# one JAX import for every command's --help. Prints, as JSON, each one's exit status (or the exception it
# raised) and its standard output.
_AS_MAIN = """
import contextlib, io, json, runpy, sys, warnings
warnings.simplefilter("ignore", RuntimeWarning)  # runpy's note on a package already imported by an earlier one
answers = {}
for line in json.loads(sys.argv[1]):
    sys.argv = list(line)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        try:
            runpy.run_module(line[0], run_name="__main__", alter_sys=True)
            code = 0
        except SystemExit as done:
            code = done.code or 0
        except Exception as error:  # the command's own failure, reported as its status, not the others'
            code = f"{type(error).__name__}: {error}"
    answers[" ".join(line)] = [code, out.getvalue()]
print(json.dumps(answers))
"""


@pytest.fixture(scope="module")
def help_answers() -> dict[str, tuple[int, str]]:
    """What every entry point (and subcommand) prints for ``--help``, with its exit status, keyed by its line."""
    lines = [
        *([m, "--help"] for m in COMMANDS),
        *(["train.experiments", c, "--help"] for c in EXPERIMENTS),
        *(["validate.gridlabd", c, "--help"] for c in GRIDLABD_REPORTS),
    ]
    done = subprocess.run(
        [sys.executable, "-c", _AS_MAIN, json.dumps(lines)], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    return {line: (code, out) for line, (code, out) in json.loads(done.stdout.splitlines()[-1]).items()}


@pytest.mark.parametrize("module", COMMANDS)
def test_help(module, help_answers):
    code, out = help_answers[f"{module} --help"]
    assert code == 0
    assert "usage:" in out and "--" in out


def test_every_program_builds_its_parser_in_one_place():
    """A module that runs as a program defines ``build_parser``, or is a ``__main__.py`` handing over to one that
    does, so that the tests of ``--help`` and of hostile argument lists find it."""
    sources = dict(SOURCES)
    stray = [
        name
        for name in PROGRAMS
        if name not in PARSER_MODULES
        and not any(f"from {parser} import main" in sources[name] for parser in PARSER_MODULES)
    ]
    assert not stray, f"programs without build_parser: {stray}"
    assert {"train.fedsac", "validate.gridlabd", "evaluate.benchmark", "validate.opendss"} <= set(COMMANDS)


@pytest.mark.parametrize("command", EXPERIMENTS)
def test_every_experiment_answers_help(command, help_answers):
    code, out = help_answers[f"train.experiments {command} --help"]
    assert code == 0
    assert out.startswith("usage: ") and f" {command} " in out.splitlines()[0]
    assert "--total-steps" in out


@pytest.mark.parametrize("command", GRIDLABD_REPORTS)
def test_every_gridlabd_report_answers_help(command, help_answers):
    code, out = help_answers[f"validate.gridlabd {command} --help"]
    assert code == 0
    assert out.startswith("usage: ") and f" {command} " in out.splitlines()[0]
    assert all(flag in out for flag in ("--workers", "--scheduler", "--out"))


def test_powerflow_csv_has_one_row_per_node_phase(capsys, standard_network):
    assert powerflow_main(["--case", "ieee123", "--format", "csv"]) == 0
    captured = capsys.readouterr()
    rows = list(csv.DictReader(io.StringIO(captured.out)))
    assert len(rows) == len(standard_network.info.node_phases)
    assert list(rows[0]) == ["node", "phase", "v_mag_pu", "v_angle_deg"]
    by_key = {(r["node"], r["phase"]): float(r["v_mag_pu"]) for r in rows}
    assert by_key[("150", "A")] == pytest.approx(1.0)
    assert by_key[("149", "A")] == pytest.approx(1 + 7 * 0.00625, abs=1e-6)  # RG1 at tap 7
    assert "losses" in captured.err and "iterations" in captured.err


def test_powerflow_islanded_table_reports_inverters(capsys):
    assert powerflow_main(["--case", "ieee123_3mg"]) == 0
    out = capsys.readouterr().out
    assert "droop steady state" in out
    rows = [line.split() for line in out.splitlines() if line.split()[1:2] in (["GFM"], ["GFL"])]
    assert [r[1] for r in rows] == ["GFM"] * 3 + ["GFL"] * 6


def test_powerflow_reports_bad_case(capsys):
    assert powerflow_main(["--case", "no_such_case"]) == 2
    assert "no such case" in capsys.readouterr().err


def test_opendss_cli_prints_the_comparison(capsys):
    from validate.opendss.crosscheck import main

    assert main(["--case", "ieee123"]) == 0
    out = capsys.readouterr().out
    assert "max |dV|" in out and "mean |dV|" in out


def test_simulate_prints_every_step_and_plots(capsys, tmp_path, monkeypatch, env_and_params):
    import jaxmg.env.simulate as simulate

    monkeypatch.setattr(simulate, "make", lambda case: env_and_params)
    png = tmp_path / "episode.png"
    assert simulate.main(["--attack", "gfm=1,dv=-0.05,t=1.0", "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    steps = [line for line in out.splitlines() if line.split() and line.split()[0].isdigit()]
    assert len(steps) == env_and_params[0].config.episode_steps
    assert "episode return" in out and "GFM 1: Vset -0.0500 pu" in out
    assert png.stat().st_size > 10_000


@pytest.mark.parametrize(
    ("attack", "message"),
    [("gfm=2,dv=-0.05,t=1", "not a grid-forming inverter"), ("gfm=1,dv=-0.05", "needs t="), ("gfm=1,x=3", "x=3")],
)
def test_simulate_rejects_a_bad_attack(capsys, monkeypatch, env_and_params, attack, message):
    import jaxmg.env.simulate as simulate

    monkeypatch.setattr(simulate, "make", lambda case: env_and_params)
    assert simulate.main(["--attack", attack]) == 2
    assert message in capsys.readouterr().err


def test_a_double_dash_as_a_repeatable_options_value_is_one_line(capsys):
    """argparse turns ``--attack=--`` into an appended empty list; found by tests/test_cli_fuzz.py."""
    import jaxmg.env.simulate as simulate

    assert simulate.main(["--attack=--"]) == 2
    err = capsys.readouterr().err
    assert err == "error: argument --attack: expected one argument\n"


def test_a_number_list_argument_keeps_its_bounds():
    import argparse

    rates = cli.number_list(positive=True, infinite=True)
    assert rates("0.02,0.1,inf") == (0.02, 0.1, float("inf"))
    assert cli.number_list()("0,0.4") == (0.0, 0.4)
    for parse, text, message in (
        (rates, "0.1,0", "must be positive, got '0.1,0'"),
        (rates, "nan", "must be positive, got 'nan'"),
        (cli.number_list(), "0.4,inf", "must be non-negative and finite, got '0.4,inf'"),
        (cli.number_list(), "0.4,,1", "must be comma-separated numbers, got '0.4,,1'"),
    ):
        with pytest.raises(argparse.ArgumentTypeError, match=f"^{message}$"):
            parse(text)


@pytest.mark.unit
def test_help_shows_the_first_paragraph_and_the_usage_lines_of_a_docstring():
    doc = "Train the agents.\n\n    python -m x --flag\n\nA long explanation\nof every option.\n"
    assert cli.help_summary(doc) == "Train the agents.\n\n    python -m x --flag"
    assert cli.help_summary("One line.\n\nMore.") == "One line."
    assert cli.help_summary(None) is None


def test_the_replay_benchmark_refuses_a_case_that_is_not_its_policys(tmp_path, capsys, monkeypatch):
    from benchmarks import replay_scaling
    from jaxmg.grid.case import load_case
    from jaxmg.runs import checkpoint as ckpt

    run = tmp_path / "run"
    monkeypatch.setattr(ckpt, "check_run_folder", lambda folder, flag=None: folder)
    monkeypatch.setattr(ckpt, "latest_record", lambda folder, note=None: (100, {"case": "ieee123_3mg"}))
    monkeypatch.setattr(ckpt, "recorded_case", lambda record, folder: load_case(record["case"]))
    assert replay_scaling.main(["--policy", str(run), "--case", "ieee123"]) == 2
    assert capsys.readouterr().err.startswith(f"error: --case ieee123: not the case of --policy {run}, which was ")
    assert replay_scaling.parse_args(["--policy", str(run), "--case", "ieee123_3mg"]).case == "ieee123_3mg"


def test_a_benchmark_without_its_optional_extra_says_so_before_any_work(tmp_path, capsys, monkeypatch):
    from benchmarks import federation_latency, train_throughput

    for module in ("stable_baselines3", "torch"):
        monkeypatch.setitem(sys.modules, module, None)  # as if not installed: importlib finds no module

    def stop(*args):  # the first measurement: stop before it
        raise KeyboardInterrupt

    monkeypatch.setattr(train_throughput, "make", lambda case: (None, None))
    monkeypatch.setattr(train_throughput, "jax_throughput", stop)
    assert train_throughput.main([]) == 130
    assert capsys.readouterr().out.splitlines() == [
        "note: stable_baselines3, torch not installed: the stable-baselines3 comparison is skipped "
        "(pip install 'jaxmg-microgrids[bench]')",
        "measuring jaxmg FedSAC: 256 envs x 32 iterations, twice (the first call compiles)",
    ]
    monkeypatch.setitem(sys.modules, "flwr", None)
    assert federation_latency.main(["--out", str(tmp_path / "latency.json")]) == 2
    assert capsys.readouterr().err == (
        "error: benchmarks.federation_latency: needs flwr (the optional extra 'federated'): "
        "pip install 'jaxmg-microgrids[federated]'\n"
    )
