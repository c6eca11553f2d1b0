"""The project's own import graph: no cycle, and no module importing from a layer above its own."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import import_graph  # noqa: E402

pytestmark = pytest.mark.unit


def test_the_import_graph_has_no_cycle():
    edges = import_graph.graph()
    assert len(edges) > 40  # the walk found the project's modules
    assert import_graph.cycles(edges) == []


def test_the_cycle_finder_sees_a_cycle():
    assert import_graph.cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_module_imports_from_a_higher_layer():
    assert import_graph.upward_edges(import_graph.graph()) == []


def test_lazy_and_relative_imports_count(tmp_path):
    modules = {"pkg": tmp_path / "pkg/__init__.py", "pkg.a": tmp_path / "pkg/a.py", "pkg.b": tmp_path / "pkg/b.py"}
    (tmp_path / "pkg").mkdir()
    modules["pkg.a"].write_text("def f():\n    from pkg import b\n    from . import b as c\n")
    assert import_graph.imports_of("pkg.a", modules["pkg.a"], modules) == {"pkg.b"}


def test_the_script_prints_the_tree_and_checks_it():
    done = subprocess.run(
        [sys.executable, str(ROOT / "tools/import_graph.py"), "--check"], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stdout[-2000:]
    assert "cycles: none" in done.stdout
    assert "  grid  -> " in done.stdout
