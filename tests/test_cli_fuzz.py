"""Every entry point's arguments, fuzzed: any argument list parses, or ends in one ``error:`` line (exit 2).

``parse_args`` runs in-process through the error boundary (:func:`jaxmg.cli.run`) with argument lists
mixing the parser's own option strings with hostile values; it must never raise (no ``SystemExit``, no
traceback) and never write: the folder the paths point into is unchanged after each example.
"""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
from entry_points import PARSER_MODULES
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxmg import cli

ROOT = Path(__file__).resolve().parents[1]

EXAMPLES_PER_MODULE = 200  # each run draws afresh (no example database), so runs add up
FIXED_VALUES = (
    "0",
    "-1",
    "1",
    "3",
    "nan",
    "inf",
    "-inf",
    "1e309",
    "",
    "abc",
    "/proc/x",
    "ieee123",
    "ieee123_3mg",
    "--",
    "paper",  # train.experiments' subcommands
    "seeds",
    "replay",  # validate.gridlabd's
    "fidelity",
    "gfm=1,dv=-0.05,t=1.0",
    "gfm=1,dv=nan,t=1",
    "Ωμέγα ∞ 電網",
)


@pytest.fixture(scope="module")
def sandbox(tmp_path_factory) -> Path:
    """A folder with a regular file and a sub-folder; each example runs with it as the working directory."""
    root = tmp_path_factory.mktemp("fuzz")
    (root / "a_file").write_text("not a folder\n")
    (root / "a_folder").mkdir()
    (root / "a_run" / "checkpoints").mkdir(parents=True)
    return root


def snapshot(root: Path) -> list[tuple[str, int]]:
    return sorted((str(p.relative_to(root)), p.stat().st_size if p.is_file() else -1) for p in root.rglob("*"))


def values(root: Path) -> st.SearchStrategy[str]:
    paths = (
        str(root / "a_file" / "under"),  # a path under a regular file
        str(root / "a_folder"),
        str(root / "a_file"),
        str(root / "a_folder" / "new" / "deeper"),
        str(root / "a_run"),  # a folder with checkpoints/, as --policy wants
    )
    return st.one_of(st.sampled_from(FIXED_VALUES + paths), st.text(max_size=12))


def tokens(root: Path, options: list[str]) -> st.SearchStrategy[str]:
    """Any token: an option string, a value, or ``--option=value``."""
    value = values(root)
    return st.one_of(
        st.sampled_from(options), value, st.builds(lambda o, v: f"{o}={v}", st.sampled_from(options), value)
    )


def argument_lists(root: Path, parser) -> st.SearchStrategy[list[str]]:
    """Token soup, and well-formed lists (positionals, then each option with a value unless it takes none),
    which reach the checks behind the parser's own."""
    commands = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if commands:  # a command with subcommands: token soup, or a subcommand then its own lists
        subcommands = [
            argument_lists(root, sub).map(lambda rest, name=name: [name, *rest])
            for name, sub in commands[0].choices.items()
        ]
        return st.one_of(st.lists(tokens(root, ["--"]), max_size=8), *subcommands)
    options = [s for a in parser._actions for s in a.option_strings if s not in ("-h", "--help")]
    takes_none = {s for a in parser._actions if a.nargs == 0 for s in a.option_strings}
    positionals = [a for a in parser._actions if not a.option_strings]
    soup = st.lists(tokens(root, options or ["--"]), max_size=8)
    if not options:
        return st.one_of(soup, st.lists(values(root), min_size=len(positionals), max_size=len(positionals)))
    pair = st.sampled_from(options).flatmap(
        lambda o: st.just([o]) if o in takes_none else st.tuples(st.just(o), values(root)).map(list)
    )
    head = st.lists(values(root), min_size=len(positionals), max_size=len(positionals))
    formed = st.builds(lambda h, ps: h + [t for p in ps for t in p], head, st.lists(pair, max_size=6))
    return st.one_of(soup, formed)


@pytest.mark.parametrize("name", PARSER_MODULES)
def test_any_argument_list_parses_or_ends_in_one_line(name, sandbox, capsys):
    module = importlib.import_module(name)

    @settings(
        max_examples=EXAMPLES_PER_MODULE,
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture],
    )
    @given(argv=argument_lists(sandbox, module.build_parser()))
    def check(argv):
        before = snapshot(sandbox)
        capsys.readouterr()
        cwd = os.getcwd()
        os.chdir(sandbox)  # a relative path lands in the sandbox, where a write would show
        try:
            code = cli.run(lambda: (module.parse_args(argv), 0)[1])
        finally:
            os.chdir(cwd)
        err = capsys.readouterr().err
        assert code in (0, 2), (argv, code, err)
        if code == 2:
            assert err.startswith("error: ") and err.endswith("\n") and err.count("\n") == 1, (argv, err)
            assert "\r" not in err, (argv, err)
        assert snapshot(sandbox) == before, argv

    check()


DATA_LOADING = [
    ("jaxmg.grid.powerflow",),
    ("jaxmg.env.simulate",),
    ("train.fedsac", "--n-envs", "1", "--total-steps", "10"),
    ("train.experiments", "paper"),
    ("train.experiments", "seeds"),
    ("validate.opendss",),
    ("validate.gridlabd", "fidelity"),
    ("benchmarks.powerflow",),
    ("benchmarks.env_throughput",),
    ("benchmarks.train_throughput",),
    ("benchmarks.gridlabd_vs_jax",),
]


@pytest.mark.slow
@pytest.mark.parametrize("command", DATA_LOADING, ids=lambda c: c[0])
def test_a_missing_network_data_folder_ends_in_one_line(command, tmp_path):
    env = {**os.environ, "JAXMG_NETWORK_DATA": "/nonexistent", "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-m", *command], capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path
    )
    assert done.returncode == 2, done.stderr
    assert done.stderr == "error: /nonexistent, field 'JAXMG_NETWORK_DATA', value '/nonexistent': no such folder\n"
    assert list(tmp_path.iterdir()) == []  # nothing written for a run that could not start
