"""Checkpoints of a training run (orbax): the whole train state plus a JSON record of what made it.

The train state holds every agent's parameters and optimizer states, the replay buffer, the RNG, the step
counters, the observation statistics and the running environments, so a resumed run continues exactly.
The record holds the training configuration, the fingerprint of the network case (a hash of its data
files) and the versions. Orbax writes each checkpoint to a temporary folder and renames it when complete,
so a killed run leaves no half-written checkpoint; one that is damaged or from another case is refused.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

from jaxmg.grid.case import Case
from jaxmg.provenance import case_fingerprint, git_revision
from jaxmg.rl.sac import SACConfig
from jaxmg.rl.trainer import TrainConfig, TrainState


class CheckpointError(RuntimeError):
    pass


def config_to_json(config: TrainConfig) -> dict[str, Any]:
    return dataclasses.asdict(config)


def config_from_json(data: dict[str, Any]) -> TrainConfig:
    sac = dict(data["sac"])
    sac["hidden"] = tuple(sac["hidden"])
    return TrainConfig(**{**data, "sac": SACConfig(**sac)})


def manager(folder: Path) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(
        folder.resolve() / "checkpoints",
        options=ocp.CheckpointManagerOptions(max_to_keep=2, create=True),
    )


def save(checkpoints: ocp.CheckpointManager, state: TrainState, record: dict[str, Any]) -> None:
    step = int(state.iteration)
    checkpoints.save(
        step, args=ocp.args.Composite(state=ocp.args.StandardSave(state), record=ocp.args.JsonSave(record))
    )
    checkpoints.wait_until_finished()


def latest_record(folder: Path) -> tuple[int, dict[str, Any]]:
    """The newest complete checkpoint's step and record, or a clear error."""
    checkpoints = manager(folder)
    step = checkpoints.latest_step()
    if step is None:
        raise CheckpointError(f"{folder}: no complete checkpoint to resume from")
    try:
        record = checkpoints.restore(step, args=ocp.args.Composite(record=ocp.args.JsonRestore()))["record"]
    except Exception as error:  # orbax raises many kinds for damaged folders
        raise CheckpointError(f"{folder}: checkpoint {step} is damaged or incomplete ({error})") from None
    return step, record


def restore(folder: Path, step: int, template: TrainState) -> TrainState:
    """The train state of checkpoint ``step``, checked against ``template``'s structure and shapes."""
    abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, template)
    try:
        restored = manager(folder).restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))[
            "state"
        ]
    except Exception as error:
        raise CheckpointError(f"{folder}: checkpoint {step} is damaged or incomplete ({error})") from None
    return restored


def check_record(record: dict[str, Any], case: Case, folder: Path) -> None:
    expected = case_fingerprint(case)
    if record.get("case") != case.name or record.get("case_fingerprint") != expected:
        raise CheckpointError(
            f"{folder}: the checkpoint was trained on case {record.get('case')!r} with data fingerprint "
            f"{str(record.get('case_fingerprint'))[:12]}..., not on {case.name!r} as it is now ({expected[:12]}...)"
        )


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write through a temporary file and rename, so the file is never half-written."""
    temporary = path.with_suffix(path.suffix + ".tmp")
    temporary.write_text(json.dumps(data, indent=2, sort_keys=True))
    temporary.replace(path)


__all__ = [
    "CheckpointError",
    "case_fingerprint",
    "check_record",
    "config_from_json",
    "config_to_json",
    "git_revision",
    "latest_record",
    "manager",
    "restore",
    "save",
    "write_json",
]
