"""Checkpoints of a training run (orbax): the whole train state plus a JSON record of what made it.

The train state holds every agent's parameters and optimizer states, the replay buffer, the RNG, the step
counters, the observation statistics and the running environments, so a resumed run continues exactly.
The record holds the training configuration (a dataclass written as JSON and read back by its type hints,
so a new field needs no code here), the case's name, folder and fingerprint (a hash of its data files) and
the versions. Reading a run (``latest_record``, ``restore``) never writes into its folder. Orbax writes
each checkpoint to a temporary folder and renames it when complete, so a killed run leaves no half-written
checkpoint; one that is damaged or from another case is refused.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import jax
import orbax.checkpoint as ocp

from jaxmg.errors import DataError, InputError
from jaxmg.grid.case import Case, load_case
from jaxmg.provenance import case_fingerprint, git_revision
from jaxmg.rl.trainer import MODES, TrainConfig, TrainState

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")  # a dataclass


class CheckpointError(InputError):
    """A training folder without a usable run: none there, damaged, or from other data."""


def config_to_json(config: TrainConfig) -> dict[str, Any]:
    return dataclasses.asdict(config)


def from_json(cls: type[T], data: Any, where: str = "config") -> T:
    """The dataclass ``cls`` from its ``dataclasses.asdict`` JSON, nested dataclasses and tuples by type hint.

    A field missing from ``data`` takes its default (a run saved by a version without that field); an unknown
    one is refused.
    """
    if not isinstance(data, dict):
        raise CheckpointError(f"{where}: expected a JSON object, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        raise CheckpointError(f"{where}: unknown field(s) {unknown} for {cls.__name__}")
    try:
        return cls(**{name: _decode(hints[name], value, f"{where}.{name}") for name, value in data.items()})
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"{where}: {error}") from None


def _decode(hint: Any, value: Any, where: str) -> Any:
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return from_json(hint, value, where)
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_decode(args[0], v, where) for v in value)
        return tuple(_decode(a, v, where) for a, v in zip(args, value, strict=True))
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def config_from_json(data: dict[str, Any]) -> TrainConfig:
    if "mode" in data:  # a run saved with a single mode field: it names one of the presets
        rest = {k: v for k, v in data.items() if k != "mode"}
        data = {**rest, **MODES[data["mode"]]}
    return from_json(TrainConfig, data)


def manager(folder: Path) -> ocp.CheckpointManager:
    """The checkpoints of a training folder, for saving (creates ``folder/checkpoints``)."""
    return ocp.CheckpointManager(
        folder.resolve() / "checkpoints",
        options=ocp.CheckpointManagerOptions(max_to_keep=2, create=True),
    )


def check_run_folder(folder: Path, flag: str | None = None) -> Path:
    """``folder`` if it is a training run (a folder with ``checkpoints/``), read-only; else a one-line
    :class:`CheckpointError` that starts with ``flag`` when one is given."""
    where = f"{flag} {folder}" if flag else f"{folder}"
    try:
        is_folder, has_checkpoints = folder.is_dir(), (folder / "checkpoints").is_dir()
    except OSError as error:  # a name too long
        raise CheckpointError(f"{where}: not a usable path ({error})") from None
    if not is_folder:
        raise CheckpointError(f"{where}: not a folder (a training run is a folder with checkpoints/)")
    if not has_checkpoints:
        raise CheckpointError(f"{where}: not a training run (no checkpoints/ folder)")
    return folder


def _reader(folder: Path) -> ocp.CheckpointManager:
    """The checkpoints of an existing training folder, read-only: a wrong folder is left as it was."""
    check_run_folder(folder)
    return ocp.CheckpointManager(folder.resolve() / "checkpoints", options=ocp.CheckpointManagerOptions(create=False))


def save(checkpoints: ocp.CheckpointManager, state: TrainState, record: dict[str, Any]) -> None:
    step = int(state.iteration)
    checkpoints.save(
        step, args=ocp.args.Composite(state=ocp.args.StandardSave(state), record=ocp.args.JsonSave(record))
    )
    checkpoints.wait_until_finished()


def latest_record(folder: Path) -> tuple[int, dict[str, Any]]:
    """The newest complete checkpoint's step and record, or a clear error."""
    checkpoints = _reader(folder)
    try:
        step = checkpoints.latest_step()
        if step is None:
            raise CheckpointError(f"{folder}: no complete checkpoint in {folder / 'checkpoints'}")
        try:
            record = checkpoints.restore(step, args=ocp.args.Composite(record=ocp.args.JsonRestore()))["record"]
        except Exception as error:  # orbax raises many kinds for damaged folders
            raise CheckpointError(f"{folder}: checkpoint {step} is damaged or incomplete ({error})") from None
    finally:
        checkpoints.close()
    return step, record


def restore(folder: Path, step: int, template: TrainState) -> TrainState:
    """The train state of checkpoint ``step``, checked against ``template``'s structure and shapes.

    A checkpoint of the layout without an ``aggregation`` field restores too: its ``last_aggregate`` field (which
    that layout held for the configs that read the last aggregate) becomes the state of every step of the
    aggregation chain that keeps one.
    """
    abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, template)
    checkpoints = _reader(folder)
    try:
        stored = _stored_fields(folder, step)
        before_chain_state = "aggregation" not in stored
        if before_chain_state:
            abstract = _without_chain_state(abstract, "last_aggregate" in stored, f"{folder}: checkpoint {step}")
        try:
            restored = checkpoints.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
        except Exception as error:
            raise CheckpointError(f"{folder}: checkpoint {step} is damaged or incomplete ({error})") from None
    finally:
        checkpoints.close()
    state = restored["state"]
    if not before_chain_state:
        return state
    last = state.pop("last_aggregate", None)
    kept = tuple(last if jax.tree_util.tree_leaves(own) else own for own in template.aggregation)
    return template.replace(**state, aggregation=kept)


def _stored_fields(folder: Path, step: int) -> set[str]:
    """The top-level fields of the train state that checkpoint ``step`` holds."""
    handlers = {"state": ocp.StandardCheckpointHandler(), "record": ocp.JsonCheckpointHandler()}
    options = ocp.CheckpointManagerOptions(create=False)
    reader = ocp.CheckpointManager(folder.resolve() / "checkpoints", options=options, item_handlers=handlers)
    try:
        return set(reader.item_metadata(step)["state"].keys())
    except Exception as error:
        raise CheckpointError(f"{folder}: checkpoint {step} is damaged or incomplete ({error})") from None
    finally:
        reader.close()


def _without_chain_state(abstract: TrainState, has_last_aggregate: bool, where: str) -> dict[str, Any]:
    """The abstract state of a checkpoint without an ``aggregation`` field: the other fields, and the
    ``last_aggregate`` that every step of the chain with a state (a top-level one) keeps."""
    fields = {f.name: getattr(abstract, f.name) for f in dataclasses.fields(abstract) if f.name != "aggregation"}
    keeping = [own for own in abstract.aggregation if jax.tree_util.tree_leaves(own)]
    if has_last_aggregate and not keeping:
        raise CheckpointError(
            f"{where}: written with the train state's `last_aggregate` field, which lives in `aggregation` for the "
            "configs that read it, and this config's aggregation reads none"
        )
    if keeping and not has_last_aggregate:
        raise CheckpointError(
            f"{where}: written without the train state's `aggregation` field or a `last_aggregate`, which this "
            "config's aggregation reads"
        )
    return {**fields, "last_aggregate": keeping[0]} if keeping else fields


def check_record(record: dict[str, Any], case: Case, folder: Path) -> None:
    expected = case_fingerprint(case)
    if record.get("case") != case.name or record.get("case_fingerprint") != expected:
        raise CheckpointError(
            f"{folder}: the checkpoint was trained on case {record.get('case')!r} with data fingerprint "
            f"{str(record.get('case_fingerprint'))[:12]}..., not on {case.name!r} as it is now ({expected[:12]}...)"
        )


def case_record(case: Case, given: str | Path) -> dict[str, str]:
    """What a run's record says of its case: the name and data fingerprint, and for a case given as a
    folder (a user's own case) that folder, resolved, so evaluation finds it again from anywhere. A case
    given by name is found by name again, in the network-data root of the time."""
    record = {"case": case.name, "case_fingerprint": case_fingerprint(case)}
    if Path(given).is_dir():
        record["case_folder"] = str(case.folder.resolve())
    return record


def recorded_case(record: dict[str, Any], folder: Path) -> Case:
    """The case a run was trained on: from its recorded folder if it has one that still exists, else by
    name; checked against the recorded fingerprint."""
    recorded = record.get("case_folder")
    source = recorded if recorded and Path(recorded).is_dir() else record.get("case")
    if not isinstance(source, str):
        raise CheckpointError(f"{folder}: the run's record names no case (case {source!r})")
    try:
        case = load_case(source)
    except DataError as error:
        raise CheckpointError(f"{folder}: the run's case {source!r} cannot be loaded ({error})") from None
    check_record(record, case, folder)
    return case


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write through a temporary file and rename, so the file is never half-written."""
    temporary = path.with_suffix(path.suffix + ".tmp")
    temporary.write_text(json.dumps(data, indent=2, sort_keys=True))
    temporary.replace(path)


__all__ = [
    "CheckpointError",
    "case_fingerprint",
    "case_record",
    "check_record",
    "config_from_json",
    "config_to_json",
    "from_json",
    "git_revision",
    "latest_record",
    "manager",
    "recorded_case",
    "restore",
    "save",
    "write_json",
]
