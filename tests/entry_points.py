"""The project's command-line entry points, found in its source rather than listed by hand.

A command is a module of the library or of a command folder that defines ``build_parser()``, the parser its
``parse_args`` and ``main`` use; a package whose ``__main__.py`` hands over to such a module is a command too. The tests
of ``--help`` and of hostile argument lists both read these tuples, so a new command is tested by both the
day it exists, and a module that runs as a program without ``build_parser`` fails
``test_every_program_builds_its_parser_in_one_place``.
"""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COMMAND_PACKAGES = ("jaxmg", "train", "evaluate", "validate", "benchmarks")
MAIN_GUARD = 'if __name__ == "__main__":'


def _sources() -> list[tuple[str, str]]:
    """Each Python module of the command packages as (dotted name, source), in a fixed order."""
    return [
        (".".join(path.relative_to(ROOT).with_suffix("").parts), path.read_text())
        for package in COMMAND_PACKAGES
        for path in sorted((ROOT / package).rglob("*.py"))
    ]


SOURCES = _sources()
# Modules that define the parser, by import name (a package's program as ``package.__main__``).
PARSER_MODULES = tuple(name for name, text in SOURCES if "\ndef build_parser(" in text)
# Every program as ``python -m`` names it: the parser modules, and the packages that only hand over to one.
COMMANDS = tuple(
    sorted(
        {name.removesuffix(".__main__") for name in PARSER_MODULES}
        | {name.removesuffix(".__main__") for name, _ in SOURCES if name.endswith(".__main__")}
    )
)
# Modules that run as a program: a main guard, or a package's ``__main__.py``.
PROGRAMS = tuple(name for name, text in SOURCES if MAIN_GUARD in text or name.endswith(".__main__"))
