"""Print every function longer than a limit, and check that each one says why it is long.

    python tools/long_functions.py [PATH ...] [--limit 80] [--check]

A function's length is its lines from the ``def`` (or its first decorator) to its last statement, nested
functions included; a nested function is listed on its own too, under its qualified name (``outer.inner``).
Each is printed as ``path:line name length``, followed by ``(long: in its docstring)`` when it says why.
``--check`` exits 1 when a listed function's docstring lacks the word ``long:`` followed by the reason (a
table that reads best in one piece, a generated body...), so that a long function is a decision written down,
not an accident. PATHs are files or folders (default: the project's packages and ``tools``).
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections.abc import Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout's jaxmg, installed or not
from jaxmg.cli import positive_int

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PATHS = ("jaxmg", "train", "evaluate", "validate", "benchmarks", "tools")
DEFAULT_LIMIT = 80
EXCUSE = "long:"

Function = ast.FunctionDef | ast.AsyncFunctionDef


def python_files(paths: list[Path]) -> list[Path]:
    """The ``.py`` files of ``paths`` (folders searched recursively), sorted."""
    found: set[Path] = set()
    for path in paths:
        found.update(sorted(path.rglob("*.py")) if path.is_dir() else [path])
    return sorted(found)


def functions(tree: ast.AST, prefix: str = "") -> Iterator[tuple[str, Function]]:
    """Every function under ``tree`` with its qualified name (classes and enclosing functions as prefixes)."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            name = f"{prefix}{node.name}"
            yield name, node
            yield from functions(node, f"{name}.")
        elif isinstance(node, ast.ClassDef):
            yield from functions(node, f"{prefix}{node.name}.")
        else:
            yield from functions(node, prefix)


def length(node: Function) -> int:
    """Lines from the first decorator (or the ``def``) to the end of the body."""
    first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
    return (node.end_lineno or node.lineno) - first + 1


def long_functions(paths: list[Path], limit: int) -> list[tuple[Path, int, str, int, bool]]:
    """(path, line, qualified name, length, excused) of every function of ``paths`` longer than ``limit`` lines;
    ``excused``: its docstring says why (:data:`EXCUSE`)."""
    found = []
    for path in python_files(paths):
        tree = ast.parse(path.read_text(), str(path))
        for name, node in functions(tree):
            lines = length(node)
            if lines > limit:
                excused = EXCUSE in (ast.get_docstring(node) or "")
                found.append((path, node.lineno, name, lines, excused))
    return found


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("paths", nargs="*", type=Path, help="files or folders (default: the project's packages)")
    parser.add_argument(
        "--limit", type=positive_int, default=DEFAULT_LIMIT, help=f"most lines (default {DEFAULT_LIMIT})"
    )
    parser.add_argument("--check", action="store_true", help=f"exit 1 if a long function's docstring lacks {EXCUSE!r}")
    args = parser.parse_args(argv)
    paths = args.paths or [ROOT / name for name in DEFAULT_PATHS]
    missing = [path for path in paths if not path.exists()]
    if missing:
        parser.error(f"argument paths: no such file or folder: {missing[0]}")
    found = long_functions(paths, args.limit)
    for path, line, name, lines, excused in found:
        shown = path.resolve().relative_to(ROOT) if path.resolve().is_relative_to(ROOT) else path
        print(f"{shown}:{line} {name} {lines}" + (f" ({EXCUSE} in its docstring)" if excused else ""))
    unexcused = sum(not excused for *_, excused in found)
    print(f"{len(found)} functions over {args.limit} lines, {unexcused} without a reason", file=sys.stderr)
    return 1 if args.check and unexcused else 0


if __name__ == "__main__":
    sys.exit(main())
