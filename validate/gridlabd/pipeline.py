"""The chain every GridLAB-D report runs: load the trained run, turn its cases into specs, run them on GridLAB-D
as Dask tasks, judge them by the rule the JAX evaluation uses, write the report atomically and plot.

The subcommands of ``python -m validate.gridlabd`` (:mod:`validate.gridlabd.replay`, ``suite``, ``attacks``,
``fidelity``) differ in which cases they build and what they compare; the steps here are what they share, so a
case means the same spec, timing and verdict in every report. A report of a trained run rolls its cases out in
JAX before it schedules them on GridLAB-D: the JAX side is quick and fails fast, before hours of GridLAB-D.

On GridLAB-D a case's observations are normalized by the voltages GridLAB-D itself shows before the attack,
as an owner would measure them. GridLAB-D runs 1 ms steps, one core per case, so a report takes minutes per
case. Every case is a task of Dask distributed (:mod:`validate.cosim.scheduling`): on a local cluster of
``--workers`` processes, or on the cluster of the scheduler at ``--scheduler``. An interrupted report resumes:
cases already run with the same settings are read back from the report's ``cases/``.

Benign events (load and GFL output steps, :mod:`jaxmg.env.events`, the suite's benign families) are not
replayed: the exported GLM holds the loads as fixed ZIP ``load`` objects and the GFLs' ``Pref``/``Qref`` as
constants, and the federate publishes voltages and writes only the GFMs' set-points. Replaying them takes
either a GridLAB-D ``player`` per load (its ``constant_power_A/B/C`` scaled from the event's instant, written
from :func:`jaxmg.env.events.event_inputs_numpy` on the 1 ms grid) or the federate setting the loads'
``constant_power_X`` and the GFLs' ``Pref``/``Qref`` at the switching step, as it sets the attacked Vset;
until then the unnecessary-action rate is measured on the JAX model only.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from jaxmg.grid.case import Case
from jaxmg.provenance import git_revision
from validate.cosim.protocol import CaseSpec
from validate.cosim.scheduling import Job, run_cases

WARMUP_S = 1.0
SETTLE_S = 2.5  # after the attack, the voltage loop (slowest mode -6.3 /s) has settled to 1e-6
TRACE_EVERY_STEPS = 10
CASE_TIMEOUT_S = 3600.0
# A calibrated case's record (validate.gridlabd.calibrate) and its field naming the source case's folder,
# relative to the calibrated case's own folder.
CALIBRATION_RECORD = "calibration.json"
SOURCE_FIELD = "source_case_folder"
COST_PARTS = ("model_load", "helics_connect", "warmup", "episode")  # a case's cost_s (validate.gridlabd.federate)


# --- load ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TrainedRun:
    """A training run's last checkpoint, as :func:`jaxmg.runs.trained.load_trained` gives it."""

    case: Case
    env: Any
    params: Any
    trainer: Any
    state: Any
    step: int

    def policy(self, channel=None) -> tuple:
        """The trained agents as a JAX controller ``(policy, carry)``, their messages over ``channel``
        (:class:`jaxmg.rl.messages.MessageChannel`; None: healthy links)."""
        from jaxmg.runs.trained import policy_fn

        return policy_fn(self.trainer, self.state, channel)

    def gfm_bus_labels(self) -> list[str]:
        """The agents' GFM buses, as the plots name their panels."""
        return [f"bus {self.case.gfms[g].number}" for g in self.env.agent_gfm_index]


@dataclasses.dataclass(frozen=True)
class Owners:
    """The owners' controller files (one per owner) and their digest: a report resumes only the cases of the same
    files."""

    paths: tuple[Path, ...]
    digest: str

    @classmethod
    def of(cls, paths: list[Path]) -> Owners:
        """The files ``paths`` (in the owners' order) and the sha256 of their bytes."""
        return cls(tuple(paths), hashlib.sha256(b"".join(path.read_bytes() for path in paths)).hexdigest())


def load_run(policy: Path) -> TrainedRun:
    """The run of ``--policy`` (its folder already checked by the command line)."""
    from jaxmg.runs.trained import load_trained
    from validate.cosim.owner_policy import check_carried

    run = TrainedRun(*load_trained(policy))
    gridlabd_case(run.case)  # refuses, before anything is written, a case GridLAB-D cannot run
    check_carried(run.trainer)  # and agents the owners' federates cannot run
    return run


def export_policy_owners(run: TrainedRun, folder: Path) -> Owners:
    """Each owner's own actor file of the trained agents (:mod:`validate.cosim.owner_policy`) in ``folder``."""
    from validate.cosim.owner_policy import export_owner_policies

    return Owners.of(export_owner_policies(run.env, run.trainer, run.state, folder))


# --- cases ---------------------------------------------------------------------------------------------------


def at_integration_steps(trace: np.ndarray, dt: float) -> np.ndarray:
    """A GridLAB-D trace (one sample every ``TRACE_EVERY_STEPS`` 1 ms steps, leading axis) at the ends of the
    JAX model's integration steps of ``dt`` seconds."""
    stride = round(dt / (TRACE_EVERY_STEPS * 1e-3))
    return trace[stride - 1 :: stride]


def gridlabd_case(case: Case) -> Case:
    """The case GridLAB-D runs for ``case``: itself, or for a calibrated case (``validate.gridlabd calibrate``'s,
    a model of GridLAB-D running its source) the source case it was fitted to, whose folder its
    ``calibration.json`` names. A calibrated case's constants describe GridLAB-D's behaviour; exporting them to
    GridLAB-D would apply them twice."""
    from jaxmg.errors import DataError
    from jaxmg.grid.case import load_case

    record = case.folder / CALIBRATION_RECORD
    if not record.is_file():
        return case
    try:
        source = json.loads(record.read_text())[SOURCE_FIELD]
    except (ValueError, KeyError, TypeError):
        raise DataError(
            record, None, SOURCE_FIELD, None, "a calibrated case must name the case it was fitted to"
        ) from None
    folder = Path(source)
    return load_case(folder if folder.is_absolute() else (case.folder / folder).resolve())


def case_spec(case: Case, env, row: dict, episode_steps: int, **extra) -> CaseSpec:
    """The GridLAB-D case of one attack ``row`` (:func:`scenario_rows`) on :func:`gridlabd_case` of ``case``: the
    replay's warm-up, trace stride and the environment's timing and owners; ``extra``: the spec's optional fields
    (faults, sequences, snapshots)."""
    from jaxmg.env.attacks import ATTACK_FIELDS

    return CaseSpec(
        case=str(gridlabd_case(case).folder.resolve()),
        **{key: list(row[key]) for key in ATTACK_FIELDS},
        episode_steps=episode_steps,
        control_interval_s=env.config.control_interval_s,
        jax_step_s=env.config.integration_step_s,
        warmup_s=WARMUP_S,
        trace_every_steps=TRACE_EVERY_STEPS,
        agent_inverters=[list(a) for a in env.agent_inverters],
        **extra,
    )


def scenario(row: dict):
    """One row of :func:`scenario_rows` as an attack scenario (float32, as the environment holds it)."""
    from jaxmg.env.attacks import scenario_from_row

    return scenario_from_row(row)


def scenario_rows(scenarios) -> list[dict]:
    """Per scenario of a table, its per-GFM fields as plain lists (``ATTACK_FIELDS``)."""
    from jaxmg.env.attacks import scenario_row

    return [scenario_row(scenarios.take(k)) for k in range(len(scenarios))]


def first_start(row: dict) -> float:
    """A row's first attack instant over its attacked GFMs (a coordinated attack's first)."""
    return min(s for s, on in zip(row["start_s"], row["attacked"], strict=True) if on)


# --- schedule on GridLAB-D -----------------------------------------------------------------------------------


def schedule(jobs: list[Job], folder: Path, args: argparse.Namespace, label: str) -> tuple[dict, float]:
    """Every job as a task of Dask distributed on ``--workers`` or ``--scheduler``, its arrays in ``folder``.

    Returns:
        Per job name its result arrays (:func:`validate.cosim.orchestrator.run_case`), and the wall time.
    """
    return run_cases(
        jobs, folder, workers=args.workers, scheduler=args.scheduler, label=label, timeout_s=CASE_TIMEOUT_S
    )


# --- verdicts ------------------------------------------------------------------------------------------------


def voltage_ratio(episodes: list[dict]) -> np.ndarray:
    """(cases, T, agents, inverters, 3) GridLAB-D's observed voltages over its own pre-attack ones."""
    return np.stack([e["interval_voltage"] / e["v_pre"] for e in episodes])


def recovered_on_gridlabd(episodes: list[dict], rows: list[dict], env, params, also: np.ndarray | None = None):
    """(cases,) bool: each GridLAB-D episode recovered by ``evaluate.policy``'s rule (its band, from 10 control
    steps after the row's first attack instant); ``also``: (cases, T) a condition every judged step must meet."""
    from jaxmg.env.recovery import recovered_mask

    start = np.array([first_start(r) for r in rows])
    return recovered_mask(voltage_ratio(episodes), start, env.config.control_interval_s, float(params.band), also)


def recovery_rule(band: float) -> str:
    """The recovery rule in words, as the reports state it."""
    return (
        f"inside +-{band:.0%} of the pre-attack voltages from 10 control steps after the attack "
        "to the episode end (evaluate.policy's rule)"
    )


def voltage_gap(gridlabd_voltage: np.ndarray, jax_voltage: np.ndarray) -> dict[str, float]:
    """RMS and largest difference of one episode's observed voltages on the two engines (pu)."""
    difference = gridlabd_voltage - np.asarray(jax_voltage)
    return {"rms_dv_pu": float(np.sqrt(np.mean(difference**2))), "max_dv_pu": float(np.abs(difference).max())}


# --- write ---------------------------------------------------------------------------------------------------


def provenance(args: argparse.Namespace, wall_s: float) -> dict:
    """The fields every report ends with: this command's wall time, where the cases ran, the revision."""
    return {"wall_s": wall_s, "workers": args.scheduler or args.workers, "git_revision": git_revision()}


# --- plot ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class GridLabDEpisode:
    """A GridLAB-D episode in the shape :func:`jaxmg.plots.gfm_bus_voltages` reads."""

    voltage: np.ndarray  # (T, agents, 3, 3)


def plot_engines(run: TrainedRun, jax_runs, k: int, gridlabd: dict, row: dict, path: Path, title: str) -> None:
    """Case ``k`` of the batched JAX trajectories ``jax_runs`` beside its GridLAB-D episode, GFM bus by bus."""
    import jax

    from jaxmg import plots

    plots.gfm_bus_voltages(
        run.env,
        run.params,
        [
            ("JAX", jax.tree_util.tree_map(lambda x: x[k], jax_runs), ":"),
            ("GridLAB-D", GridLabDEpisode(gridlabd["interval_voltage"]), "-"),
        ],
        first_start(row),
        run.gfm_bus_labels(),
        path,
        title=title,
    )
