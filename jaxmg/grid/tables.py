"""CSV tables read against a schema: column -> parser; a parser's ValueError becomes a DataError."""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path
from typing import Any

from jaxmg.errors import DataError

PHASES = "ABC"


def parse_text(value: str) -> str:
    value = value.strip()
    if not value:
        raise ValueError("is empty")
    return value


def parse_optional_text(value: str) -> str:
    return value.strip()


def parse_number(value: str) -> float:
    try:
        number = float(value)
    except ValueError:
        raise ValueError("is not a number") from None
    if number != number or number in (float("inf"), float("-inf")):
        raise ValueError("is not a finite number")
    return number


def parse_non_negative(value: str) -> float:
    number = parse_number(value)
    if number < 0:
        raise ValueError("must not be negative")
    return number


def parse_positive(value: str) -> float:
    number = parse_number(value)
    if number <= 0:
        raise ValueError("must be positive")
    return number


def parse_positive_int(value: str) -> int:
    try:
        number = int(value.strip())
    except ValueError:
        raise ValueError("is not an integer") from None
    if number <= 0:
        raise ValueError("must be a positive integer")
    return number


def parse_phase(value: str) -> str:
    value = value.strip().upper()
    if value not in tuple(PHASES):
        raise ValueError("must be one of A, B, C")
    return value


def parse_phasing(value: str) -> str:
    """Conductor phasing such as 'C A B N': returns the phases present, in A-B-C order."""
    letters = value.split()
    phases = [p for p in letters if p != "N"]
    if not phases or any(p not in tuple(PHASES) for p in phases) or len(set(phases)) != len(phases):
        raise ValueError("must list distinct phases A/B/C, optionally with N")
    return "".join(sorted(phases))


def parse_one_of(*choices: str) -> Callable[[str], str]:
    def parse(value: str) -> str:
        value = value.strip()
        if value not in choices:
            raise ValueError(f"must be one of {', '.join(choices)}")
        return value

    return parse


def read_table(path: Path, schema: dict[str, Callable[[str], Any]]) -> list[tuple[int, dict[str, Any]]]:
    """Rows of ``path`` as ``(line_number, {column: parsed value})``; every schema column required."""
    if not path.is_file():
        raise DataError(path, None, "(file)", str(path), "file not found")
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        header = reader.fieldnames or []
        for column in schema:
            if column not in header:
                raise DataError(path, 1, column, None, f"missing column (header has {header})")
        rows = []
        for line_number, raw in enumerate(reader, start=2):
            if not any((v or "").strip() for v in raw.values()):
                continue
            parsed = {}
            for column, parse in schema.items():
                value = raw[column]
                if value is None:
                    raise DataError(path, line_number, column, None, "row is too short")
                try:
                    parsed[column] = parse(value)
                except ValueError as error:
                    raise DataError(path, line_number, column, value, str(error)) from None
            rows.append((line_number, parsed))
    if not rows:
        raise DataError(path, None, "(file)", str(path), "table has no rows")
    return rows
