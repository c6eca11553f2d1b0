"""Configuration options declared once, on the fields of a configuration dataclass.

A field made with :func:`option` carries its help, its group of the command line, its bounds or choices and
its flag. Everything else about the option is generated from that declaration: the config's own check of
its values (:func:`check`, called by the dataclass's ``__post_init__``), the command-line flags
(:func:`add_flags`), the values a flag set (:func:`given_values`), the flag named in an error
(:meth:`ConfigError.naming`), and the checks of a TOML file of options (:func:`from_toml`), so an option is
added or changed in one place. A nested configuration dataclass (``TrainConfig.sac``) contributes its own
options under its field's name (``sac.batch_size``, a ``[sac]`` table in a file).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import tomllib
import typing
from collections.abc import Callable, Collection, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from jaxmg import cli
from jaxmg.errors import DataError

METADATA_KEY = "jaxmg.option"


@dataclass(frozen=True)
class Option:
    """What a field declares about itself as an option (see :func:`option`)."""

    help: str
    group: str
    flag: str | None = None
    low: float | None = None
    above: float | None = None
    high: float | None = None
    below: float | None = None
    choices: tuple[str, ...] | None = None

    @property
    def bounds(self) -> str | None:
        """The admitted range in words (``in [0, 1]``, ``at least 1``), or None without bounds."""
        if self.low is None and self.above is None and self.high is None and self.below is None:
            return None
        if (self.low is None and self.above is None) or (self.high is None and self.below is None):
            if self.low is not None:
                return f"at least {self.low:g}"
            if self.above is not None:
                return f"greater than {self.above:g}"
            return f"at most {self.high:g}" if self.high is not None else f"less than {self.below:g}"
        start = f"[{self.low:g}" if self.low is not None else f"({self.above:g}"
        end = f"{self.high:g}]" if self.high is not None else f"{self.below:g})"
        return f"in {start}, {end}"

    def problem(self, value: Any) -> str | None:
        """Why ``value`` is refused (``must be in [0, 1]``), or None if it is admitted."""
        if self.choices is not None:
            return None if value in self.choices else f"must be one of {self.choices}"
        if isinstance(value, float) and not math.isfinite(value):
            return "must be a finite number"
        admitted = (
            (self.low is None or value >= self.low)
            and (self.above is None or value > self.above)
            and (self.high is None or value <= self.high)
            and (self.below is None or value < self.below)
        )
        return None if admitted else f"must be {self.bounds}"


def option(
    default: Any,
    *,
    help: str,
    group: str,
    flag: str | None = None,
    low: float | None = None,
    above: float | None = None,
    high: float | None = None,
    below: float | None = None,
    choices: tuple[str, ...] | None = None,
) -> Any:
    """A dataclass field that is an option.

    Args:
        default: the field's default value.
        help: one line for ``--help``.
        group: the heading the flag is listed under in ``--help``.
        flag: the flag without its dashes (default: the field's name with dashes for underscores).
        low, above: the least admitted value, or the bound every value must exceed.
        high, below: the largest admitted value, or the bound every value must stay under.
        choices: the admitted values of a text option.

    Returns:
        A ``dataclasses.field`` whose metadata holds the :class:`Option`.
    """
    declared = Option(help, group, flag, low, above, high, below, None if choices is None else tuple(choices))
    return dataclasses.field(default=default, metadata={METADATA_KEY: declared})


@dataclass(frozen=True)
class Declared:
    """One option of a configuration dataclass: where it sits (``path``, dotted below nested configs), its
    type, default and declaration."""

    path: str
    kind: type
    default: Any
    option: Option

    @property
    def name(self) -> str:
        """The field's own name (the last part of ``path``)."""
        return self.path.rsplit(".", 1)[-1]

    @property
    def flag(self) -> str:
        """The command-line flag, with its dashes."""
        return f"--{self.option.flag or self.name.replace('_', '-')}"

    @property
    def dest(self) -> str:
        """The attribute the parsed flag sets on argparse's namespace."""
        return self.flag[2:].replace("-", "_")


def declared(cls: type) -> Iterator[Declared]:
    """Every option of the dataclass ``cls`` in field order, those of its nested configuration dataclasses
    at the place of their field."""
    hints = typing.get_type_hints(cls)
    for item in dataclasses.fields(cls):
        hint = hints[item.name]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            for inner in declared(hint):
                yield dataclasses.replace(inner, path=f"{item.name}.{inner.path}")
        elif METADATA_KEY in item.metadata:
            yield Declared(item.name, hint, item.default, item.metadata[METADATA_KEY])


def flags(cls: type) -> dict[str, str]:
    """``{field name: flag}`` of every option of ``cls`` (the names :meth:`ConfigError.naming` renders)."""
    return {item.name: item.flag for item in declared(cls)}


class ConfigError(ValueError):
    """A configuration refused by its own checks. Its message names the fields it is about, through
    ``message(name)``: ``str(error)`` names them as fields, :meth:`naming` as a command's flags."""

    def __init__(self, message: Callable[[Callable[[str], str]], str]):
        self.message = message
        super().__init__(message(lambda field: field))

    def naming(self, names: Mapping[str, str]) -> str:
        """The message with each field called by its name in ``names`` (a field not in it keeps its own)."""
        return self.message(lambda field: names.get(field, field))


def check(config: Any) -> None:
    """Raise :class:`ConfigError` for the first option field of the dataclass instance ``config`` whose value
    is out of its bounds or choices (nested configuration dataclasses check themselves)."""
    for item in dataclasses.fields(config):
        declaration = item.metadata.get(METADATA_KEY)
        value = getattr(config, item.name)
        why = None if declaration is None else declaration.problem(value)
        if why is not None:
            raise ConfigError(functools.partial(_out_of_bounds, field=item.name, why=why, value=value))


def _out_of_bounds(name: Callable[[str], str], field: str, why: str, value: Any) -> str:
    """The message of an option out of its bounds, its field called by ``name``."""
    return f"{name(field)} {why}, got {value!r}"


def build(cls: type, values: Mapping[str, Any]) -> Any:
    """``cls`` from ``values`` by dotted path (``{"sac.batch_size": 64}``); a field left out takes its default."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for item in dataclasses.fields(cls):
        inner = {path.split(".", 1)[1]: v for path, v in values.items() if path.startswith(f"{item.name}.")}
        if inner:
            kwargs[item.name] = build(hints[item.name], inner)
        elif item.name in values:
            kwargs[item.name] = values[item.name]
    return cls(**kwargs)


def values_of(config: Any) -> dict[str, Any]:
    """``{dotted path: value}`` of every option of the dataclass instance ``config``."""
    out = {}
    for item in declared(type(config)):
        value = config
        for part in item.path.split("."):
            value = getattr(value, part)
        out[item.path] = value
    return out


def _convert(item: Declared, value: Any) -> Any:
    """``value`` as the option's type (an integer for a float option is a float), or ValueError saying why."""
    if item.kind is bool:
        if not isinstance(value, bool):
            raise ValueError("must be true or false")
    elif item.kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError("must be an integer")
    elif item.kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError("must be a number")
        value = float(value)
    elif not isinstance(value, item.kind):
        raise ValueError(f"must be a {item.kind.__name__}")
    why = item.option.problem(value)
    if why is not None:
        raise ValueError(why)
    return value


def _flatten(table: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    for key, value in table.items():
        if isinstance(value, dict):
            yield from _flatten(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def from_toml(cls: type, text: str, path: Path) -> dict[str, Any]:
    """The options a TOML file sets, ``{dotted path: value}``: each key an option of ``cls`` (a nested
    config's in its own table, ``[sac]``), each value of the option's type and within its bounds.

    Args:
        cls: the configuration dataclass.
        text: the file's text.
        path: the file, for the errors.

    Raises:
        DataError: the text is not TOML, or a key is unknown, or a value is of the wrong type or out of
            bounds (naming the file, the key and the value).
    """
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise DataError(path, None, "(toml)", None, str(error)) from None
    known = {item.path: item for item in declared(cls)}
    values = {}
    for key, value in _flatten(table):
        if key not in known:
            raise DataError(path, None, key, value, f"not an option of {cls.__name__}")
        try:
            values[key] = _convert(known[key], value)
        except ValueError as error:
            raise DataError(path, None, key, value, str(error)) from None
    return values


def _argument_type(item: Declared) -> Callable[[str], Any]:
    """The argparse type of a number option: the text as the option's type, within its bounds."""
    parse = cli.integer if item.kind is int else cli.finite_float

    def argument(text: str) -> Any:
        value = parse(text)
        why = item.option.problem(value)
        if why is not None:
            raise argparse.ArgumentTypeError(f"{why}, got {text!r}")
        return value

    return argument


def add_flags(
    parser: argparse.ArgumentParser,
    cls: type,
    *,
    paths: Collection[str] | None = None,
    groups: dict[str, Any] | None = None,
    shown_default: Callable[[Declared], str] | None = None,
    default_from_field: bool = False,
    **overrides: Mapping[str, Any],
) -> None:
    """Add the flags of ``cls``'s options to ``parser``.

    Args:
        parser: the parser.
        cls: the configuration dataclass.
        paths: the options to add, by dotted path (default: all).
        groups: the argument groups by option group, filled in as groups are first met (default: the parser).
        shown_default: the default shown in an option's help (default: the field's default).
        default_from_field: whether a flag left out gives the field's default; else it gives None (not
            given), so that a preset, a file or a mode can set the field.
        overrides: per dest, ``add_argument`` keywords that replace the generated ones (a command that
            admits fewer choices).
    """
    chosen = None if paths is None else set(paths)
    for item in declared(cls):
        if chosen is not None and item.path not in chosen:
            continue
        target: Any = parser
        if groups is not None:
            if item.option.group not in groups:
                groups[item.option.group] = parser.add_argument_group(item.option.group)
            target = groups[item.option.group]
        default = shown_default(item) if shown_default else f"{item.default}"
        bounds = f"; {item.option.bounds}" if item.option.bounds else ""
        keywords: dict[str, Any] = {
            "dest": item.dest,
            "default": item.default if default_from_field else None,
            "help": f"{item.option.help} (default {default}{bounds})",
        }
        if item.kind is bool:
            keywords["action"] = argparse.BooleanOptionalAction
        elif item.option.choices is not None:
            keywords["choices"] = item.option.choices
        elif item.kind is str:
            keywords |= {"type": str, "metavar": "NAME"}
        else:
            keywords |= {"type": _argument_type(item), "metavar": "N" if item.kind is int else "X"}
        target.add_argument(item.flag, **{**keywords, **overrides.get(item.dest, {})})


def given_values(cls: type, args: argparse.Namespace) -> dict[str, Any]:
    """``{dotted path: value}`` of the options whose flag set a value on ``args`` (not None)."""
    return {item.path: getattr(args, item.dest) for item in declared(cls) if getattr(args, item.dest, None) is not None}


__all__ = [
    "ConfigError",
    "Declared",
    "Option",
    "add_flags",
    "build",
    "check",
    "declared",
    "flags",
    "from_toml",
    "given_values",
    "option",
    "values_of",
]
