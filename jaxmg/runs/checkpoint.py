"""Checkpoints of a training run (orbax): the whole train state plus a JSON record of what made it.

The train state holds every agent's parameters and optimizer states, the replay buffer, the RNG, the step
counters, the observation statistics and the running environments, so a resumed run continues exactly.
The record holds the training configuration (a dataclass written as JSON and read back by its type hints,
so a new field needs no code here), the case's name, folder and fingerprint (a hash of its data files) and
the versions. Reading a run (``latest_record``, ``restore``) never writes into its folder.

Orbax writes each checkpoint to a temporary folder and renames it when complete, so a killed run leaves no
half-written checkpoint. What orbax does not see is a checkpoint damaged afterwards (a file truncated, cut
or deleted: a full disk, a copy that stopped, a user's hand): some such damage restores without any error.
So :func:`save` then writes ``checkpoints/<step>/jaxmg_checksums.json``, the size and SHA-256 of every file of
the checkpoint; it is also the checkpoint's completeness marker. :func:`latest_record` reads the newest
checkpoint whose files all match it, saying on stderr which newer ones it passed over and why, and
:func:`restore` checks again before it reads. A run written before checksums existed has none at all: its
checkpoints are read as orbax finds them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import logging
import shutil
import sys
import threading
import time
import typing
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import jax
import orbax.checkpoint as ocp

from jaxmg import outputs
from jaxmg.cli import one_line
from jaxmg.errors import DataError, InputError
from jaxmg.grid.case import Case, load_case
from jaxmg.provenance import case_fingerprint, git_revision
from jaxmg.rl.trainer import MODES, TrainConfig, TrainState

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")  # a dataclass
CHECKSUMS = "jaxmg_checksums.json"  # in each checkpoint's folder: {file: [size, sha256]}, written last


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
    """The checkpoints of a training folder, for saving (creates ``folder/checkpoints``).

    Saving is synchronous, so that a failed write (a full disk) raises here, in the caller's thread, and the
    checksums are written once the checkpoint is complete; orbax removes the temporary folders that a
    killed save left behind.
    """
    return ocp.CheckpointManager(
        folder.resolve() / "checkpoints",
        options=ocp.CheckpointManagerOptions(
            max_to_keep=2, create=True, enable_async_checkpointing=False, cleanup_tmp_directories=True
        ),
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
    """Save ``state`` and ``record`` as the checkpoint of ``state.iteration``, then its checksums.

    A disk without room for it is an :class:`jaxmg.outputs.OutputError` before anything is written (the
    newest checkpoint's size against the free space); a write that fails all the same
    removes the temporary folder and is an ``OutputError`` too. Orbax's writer threads then fail one by one
    at exit, each with a traceback that says nothing more: they are silenced.
    """
    step = int(state.iteration)
    directory = Path(checkpoints.directory)
    needed = _checkpoint_bytes(directory)
    free = shutil.disk_usage(directory).free
    if free < needed:
        raise outputs.OutputError(
            f"cannot write checkpoint {step} in {directory} (the disk is full: it needs about "
            f"{needed / 1e6:.1f} MB, {free / 1e6:.1f} MB are free)"
        )
    try:
        with _held_back_stderr() as failed:
            try:
                checkpoints.save(
                    step,
                    args=ocp.args.Composite(
                        state=ocp.args.StandardSave(_without_empty(state)), record=ocp.args.JsonSave(record)
                    ),
                )
                checkpoints.wait_until_finished()
            except Exception:
                failed.set()
                with contextlib.suppress(Exception):
                    checkpoints.close()  # waits for orbax's pending writes, whose failures are still held back
                raise
    except Exception as error:
        for temporary in directory.glob(f"{step}.orbax-checkpoint-tmp*"):
            shutil.rmtree(temporary, ignore_errors=True)
        reason = outputs.describe_os_error(error) if isinstance(error, OSError) else one_line(str(error))[:200]
        if "os_error_code='28'" in str(error) or "No space left" in str(error):
            reason = "the disk is full"
        raise outputs.OutputError(f"cannot write checkpoint {step} in {directory} ({reason})") from None
    step_folder = directory / str(step)
    outputs.write_json(step_folder / CHECKSUMS, _checksums(step_folder))


def _checkpoint_bytes(directory: Path) -> int:
    """What the next checkpoint will take on disk: as much as the newest one (0 before the first)."""
    steps = [p for p in directory.iterdir() if p.name.isdigit()] if directory.is_dir() else []
    if not steps:
        return 0
    newest = max(steps, key=lambda p: int(p.name))
    return sum(p.stat().st_size for p in newest.rglob("*") if p.is_file())


@contextlib.contextmanager
def _held_back_stderr() -> Iterator[threading.Event]:
    """Hold back what is written to stderr (and orbax's log) during a save. Once the save succeeds it is
    written out; if the caller sets the yielded event (the save failed), it is dropped: orbax's writer threads
    then fail one by one, each with a traceback that says nothing the one-line error will not. Their last
    callbacks, orbax's log, asyncio's reports of the abandoned write tasks and the exceptions at
    interpreter exit stay silenced: the process has failed, and says so in one line."""
    held, failed = io.StringIO(), threading.Event()
    real, absl = sys.stderr, logging.getLogger("absl")
    level = absl.level
    sys.stderr = held
    absl.setLevel(logging.CRITICAL)
    try:
        yield failed
    finally:
        if failed.is_set():
            time.sleep(0.5)  # the pending writes' callbacks, still into ``held``
            sys.unraisablehook = lambda _: None
            threading.excepthook = lambda _: None
            logging.disable(logging.CRITICAL)  # asyncio's "Task exception was never retrieved", at collection
            warnings.simplefilter("ignore")  # and its "coroutine ... was never awaited", at exit
        sys.stderr = real
        if not failed.is_set():
            absl.setLevel(level)
            sys.stderr.write(held.getvalue())


def _checksums(step_folder: Path) -> dict[str, list]:
    """``{relative path: [size, sha256]}`` of every file of a checkpoint but its checksum file."""
    sums = {}
    for path in sorted(p for p in step_folder.rglob("*") if p.is_file() and p.name != CHECKSUMS):
        digest = hashlib.sha256()
        with path.open("rb") as handle:
            while block := handle.read(1 << 20):
                digest.update(block)
        sums[str(path.relative_to(step_folder))] = [path.stat().st_size, digest.hexdigest()]
    return sums


def damage(folder: Path, step: int, checked_run: bool = True) -> str | None:
    """Why checkpoint ``step`` of the run in ``folder`` cannot be trusted, or None if every file matches its
    checksum. ``checked_run``: whether the run writes checksums (a checkpoint of such a run without its
    checksum file was stopped before it was complete)."""
    step_folder = folder.resolve() / "checkpoints" / str(step)
    try:
        expected = json.loads((step_folder / CHECKSUMS).read_text())
    except FileNotFoundError:
        return "it has no checksums: it was stopped before it was complete" if checked_run else None
    except (OSError, ValueError) as error:
        return f"its checksum file cannot be read ({error})"
    for name, (size, _) in sorted(expected.items()):
        path = step_folder / name
        if not path.is_file():
            return f"{name} is missing"
        if path.stat().st_size != size:
            return f"{name} holds {path.stat().st_size} of its {size} bytes"
    actual = _checksums(step_folder)
    for name, (_, digest) in sorted(expected.items()):
        if actual[name][1] != digest:
            return f"{name} differs from its checksum"
    return None


def _writes_checksums(folder: Path) -> bool:
    """Whether the run in ``folder`` writes checksums (some checkpoint of it has its checksum file): else it was
    written before checksums existed, and its checkpoints are read as orbax finds them."""
    return any(p.is_file() for p in (folder / "checkpoints").glob(f"*/{CHECKSUMS}"))


def intact_step(folder: Path, note: Callable[[str], None] | None = None) -> int:
    """The newest checkpoint of ``folder`` whose files all match their checksums. Each newer one passed over
    is one ``note`` line (default: on stderr) saying why; none intact is a one-line :class:`CheckpointError`."""
    note = note or (lambda line: print(line, file=sys.stderr))
    checkpoints = _reader(folder)
    try:
        steps = sorted(checkpoints.all_steps(), reverse=True)
    finally:
        checkpoints.close()
    if not steps:
        raise CheckpointError(
            f"{folder}: no complete checkpoint in {folder / 'checkpoints'} (the run stopped before its first)"
        )
    checked_run = _writes_checksums(folder)
    passed: list[tuple[int, str]] = []
    for step in steps:
        why = damage(folder, step, checked_run)
        if why is None:
            for skipped, reason in passed:
                note(f"note: {folder}: checkpoint {skipped} is damaged ({reason}): reading checkpoint {step}")
            return step
        passed.append((step, why))
    reasons = "; ".join(f"checkpoint {step}: {why}" for step, why in passed)
    raise CheckpointError(f"{folder}: no intact checkpoint ({reasons})")


def latest_record(folder: Path, note: Callable[[str], None] | None = None) -> tuple[int, dict[str, Any]]:
    """The newest intact checkpoint's step and record (:func:`intact_step`), or a clear error."""
    step = intact_step(folder, note)
    checkpoints = _reader(folder)
    try:
        try:
            record = checkpoints.restore(step, args=ocp.args.Composite(record=ocp.args.JsonRestore()))["record"]
        except Exception as error:  # orbax raises many kinds for damaged folders
            raise _unreadable(folder, step, error) from None
    finally:
        checkpoints.close()
    return step, record


def _unreadable(folder: Path, step: int, error: Exception) -> CheckpointError:
    """The one line for a checkpoint that orbax cannot read (its message cut short: TensorStore's run long)."""
    return CheckpointError(f"{folder}: checkpoint {step} is damaged or incomplete ({one_line(str(error))[:300]})")


def remove_unfinished(folder: Path) -> list[Path]:
    """Remove the temporary folders of checkpoints whose save never finished (a killed run's) from the run in
    ``folder``; only its owner (:func:`jaxmg.outputs.claim`) may call this. The folders removed."""
    unfinished = sorted((folder / "checkpoints").glob("*.orbax-checkpoint-tmp*")) if folder.is_dir() else []
    for path in unfinished:
        shutil.rmtree(path, ignore_errors=True)
    return unfinished


def set_aside_newer(folder: Path, step: int) -> list[Path]:
    """Move every checkpoint of ``folder`` newer than ``step`` (damaged ones :func:`intact_step` passed over)
    to ``folder/damaged/``, out of the way of the resumed run's saves but kept; the folders they went to."""
    moved = []
    for path in sorted((folder / "checkpoints").iterdir()):
        if path.name.isdigit() and int(path.name) > step:
            target = folder / "damaged" / path.name
            suffix = 1
            while target.exists():
                target = folder / "damaged" / f"{path.name}.{suffix}"
                suffix += 1
            target.parent.mkdir(exist_ok=True)
            path.rename(target)
            moved.append(target)
    return moved


def restore(folder: Path, step: int, template: TrainState) -> TrainState:
    """The train state of checkpoint ``step``, checked against ``template``'s structure and shapes.

    A state without a training adversary (``TrainState.adversary`` None) is stored without that field, as every
    checkpoint written before adversarial training was. Checkpoints of two earlier layouts restore too. One
    without an ``aggregation`` field: its ``last_aggregate`` field (which that layout held for the configs that
    read the last aggregate) becomes the state of every step of the aggregation chain that keeps one. One whose
    agents have no message encoder (``AgentState.encoder``), written before messages existed: it restores into a
    config without messages. One whose environment states' links keep no ``heard`` corrections, written before
    the consensus base could hold lost ones: the template's (nothing heard), which no other config reads.
    """
    abstract = _without_empty(jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, template))
    why = damage(folder, step, _writes_checksums(folder))
    if why is not None:
        raise CheckpointError(f"{folder}: checkpoint {step} is damaged ({why})")
    checkpoints = _reader(folder)
    try:
        stored, stored_agent, stored_link = _stored_fields(folder, step)
        before_chain_state = "aggregation" not in stored
        before_messages = "encoder" not in stored_agent
        without_adversary = "adversary" not in stored
        before_heard = "heard" not in stored_link
        legacy = before_chain_state or before_messages or without_adversary or before_heard
        layout: Any = abstract
        if legacy:
            where = f"{folder}: checkpoint {step}"
            if before_chain_state:
                layout = _without_chain_state(abstract, "last_aggregate" in stored, where)
            else:
                layout = {f.name: getattr(abstract, f.name) for f in dataclasses.fields(abstract)}
            if before_messages:
                layout["agents"] = _without_encoder(abstract.agents, where)
            if without_adversary:
                if template.adversary is not None:
                    raise CheckpointError(f"{where}: written without the training adversary this config trains against")
                del layout["adversary"]
            if before_heard:
                layout["env_state"] = _without_heard(abstract.env_state)
        try:
            restored = checkpoints.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(layout)))
        except Exception as error:
            raise _unreadable(folder, step, error) from None
    finally:
        checkpoints.close()
    state = restored["state"]
    if not legacy:
        return _refilled(template, state)
    if before_heard:
        env_state = state["env_state"]
        link = template.env_state.link.replace(**env_state.pop("link"))
        state["env_state"] = template.env_state.replace(**env_state, link=link)
    if before_messages:
        state["agents"] = template.agents.replace(**state["agents"])
    if not before_chain_state:
        return _refilled(template, template.replace(**state))
    last = state.pop("last_aggregate", None)
    kept = tuple(last if jax.tree_util.tree_leaves(own) else own for own in template.aggregation)
    return _refilled(template, template.replace(**state, aggregation=kept))


def _without_empty(tree: Any) -> Any:
    """``tree`` with every leaf of zero size as None. Orbax cannot store an empty array, and an empty array
    holds nothing to store (the earlier readings of a one-reading history, for one): :func:`restore` takes it
    back from the template, whose shapes the config gives."""
    return jax.tree_util.tree_map(lambda leaf: None if 0 in getattr(leaf, "shape", ()) else leaf, tree)


def _refilled(template: TrainState, restored: TrainState) -> TrainState:
    """``restored`` with the template's empty leaves where :func:`_without_empty` stored None."""
    return jax.tree_util.tree_map(lambda own, stored: own if stored is None else stored, template, restored)


def _stored_fields(folder: Path, step: int) -> tuple[set[str], set[str], set[str]]:
    """The top-level fields of the train state that checkpoint ``step`` holds, those of its agents, and those of
    its environment states' links."""
    handlers = {"state": ocp.StandardCheckpointHandler(), "record": ocp.JsonCheckpointHandler()}
    options = ocp.CheckpointManagerOptions(create=False)
    reader = ocp.CheckpointManager(folder.resolve() / "checkpoints", options=options, item_handlers=handlers)
    try:
        state = reader.item_metadata(step)["state"]
        return set(state.keys()), set(state["agents"].keys()), set(state["env_state"]["link"].keys())
    except Exception as error:
        raise CheckpointError(f"{folder}: checkpoint {step} is damaged or incomplete ({error})") from None
    finally:
        reader.close()


def _without_encoder(agents: Any, where: str) -> dict[str, Any]:
    """The abstract agents of a checkpoint written before message encoders: every field but the encoder's,
    which the config must not need."""
    if jax.tree_util.tree_leaves((agents.encoder, agents.encoder_opt)):
        raise CheckpointError(f"{where}: written without message encoders, which this config's messages need")
    return {f.name: getattr(agents, f.name) for f in dataclasses.fields(agents) if f.name not in ENCODER_FIELDS}


def _without_heard(env_state: Any) -> dict[str, Any]:
    """The abstract environment states of a checkpoint written before the consensus base held lost corrections:
    every field, and of the link's every one but ``heard``."""
    fields = {f.name: getattr(env_state, f.name) for f in dataclasses.fields(env_state)}
    fields["link"] = {f.name: getattr(env_state.link, f.name) for f in dataclasses.fields(env_state.link)}
    del fields["link"]["heard"]
    return fields


# The agents' fields that checkpoints written before learned messages lack.
ENCODER_FIELDS = ("encoder", "encoder_opt")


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


__all__ = [
    "CheckpointError",
    "case_fingerprint",
    "case_record",
    "check_record",
    "config_from_json",
    "config_to_json",
    "damage",
    "from_json",
    "git_revision",
    "intact_step",
    "latest_record",
    "manager",
    "recorded_case",
    "remove_unfinished",
    "restore",
    "save",
    "set_aside_newer",
]
