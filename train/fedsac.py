"""Train the microgrid agents with FedSAC (or decentralized / centralized SAC) on the JAX environment.

    python -m train.fedsac [--preset robust|paper] [--config FILE] [--mode fed|decentralized|centralized]
                           [any option of TrainConfig] [--seed S] [--out ckpt/] [--resume]

Every option of a run is a field of ``jaxmg.rl.trainer.TrainConfig`` (``jaxmg.rl.options`` makes the flags,
their help and bounds from the fields' declarations). A run's configuration is resolved in four layers, each
over the one before: the fields' defaults (the paper's), the preset (``--preset``, a TOML file of
``jaxmg/rl/presets/``, by default ``robust``) with a user's TOML file of fields over it (``--config FILE``; a
copy of a preset file is a good start), the method (``--mode``), and last the flags given on the command line.

A method is a choice of learners (one per microgrid, or one central learner on everything) and of the
aggregator that combines the per-agent critics after ``--fed-start`` updates and every ``--fed-every``
updates; clipped double-Q serves the first ``--twin-fraction`` of the updates. ``--mode`` names the paper's
methods (``jaxmg.rl.trainer.MODES``): ``fed`` (the default) is per-agent learners averaging their critics
with twin critics for half the updates, ``decentralized`` and ``centralized`` plain SAC without aggregation.

What the agents face and see is a second, orthogonal choice, the preset: ``robust`` trains on randomised
attacks, faults and benign episodes (``jaxmg.env.training``) with incremental actions, observations in units of
the band and a tracking reward, behind the owners' voltage alarm once deployed; ``paper`` is the paper's pool in
a fault-free grid. The presets' training lengths, like the other hyper-parameters, are chosen on training draws
with ``python -m evaluate.selection`` (never on the test families of ``evaluate.benchmark``).

``--adversarial-sensor PU`` trains the actors against false data on the meters (adversarial training): on every
batch, PGD finds the perturbation of every reading within ``PU`` that changes the deterministic policy's action
most, and the actor's loss pays ``--adversarial-weight`` times the squared change (the smoothness regulariser
of SA-DDPG, inside the jitted loop; ``python -m evaluate.attack`` measures what it buys).

``--poisoning NAME`` makes owner ``--poisoned-owner`` a compromised one: it sends that poisoning
(``jaxmg.rl.poisoning``) to every aggregation in place of its critic; ``python -m train.experiments poisoning``
trains every aggregator against every poisoning. ``--dp-clip-norm C --dp-noise-multiplier Z`` clips every
owner's critic update to C and adds Gaussian noise of Z C to their sum (``jaxmg.rl.privacy``; with
``--aggregator mean`` or ``secagg``); ``run.json`` records the owner-level (epsilon, delta) of the run,
accounted by ``dp_accounting``.

``--message-size N`` lets every owner send its neighbours a learned message of N entries every interval
(``jaxmg.rl.messages``), lost with ``--message-loss`` and late with ``--message-late`` in training.
``--message-dp-clip-norm C --message-dp-noise-multiplier Z`` clips every message to C and adds Gaussian noise
of 2 Z C to it (``jaxmg.rl.message_privacy``), and ``--message-epsilon E`` in place of Z picks the smallest
noise that keeps one reading's epsilon over the whole training at E; ``run.json`` records that epsilon and
the deployed one.

``--vertical-embedding K`` gives the owners a vertical critic (``jaxmg.rl.vertical``): every owner's encoder
embeds its observation and action in K entries, the embeddings are combined by ``--vertical-rule`` (a rule of
the aggregation registry, ``secagg`` among them), and every owner's critic reads its own observation beside the
combination; the actors still act on their own observations alone.

The collect + update loop runs ``--chunk`` iterations per jitted call (one iteration = one step of every
environment + ``--updates-per-iteration`` gradient steps of every agent). After each chunk it logs the
agents' mean episode returns, losses and the share of solves that did not converge to ``OUT/progress.csv``
and to TensorBoard (``OUT/tb``); past ``--max-nonconverged`` of them it stops. Every ``--checkpoint-every``
iterations it saves the whole train state (orbax, ``OUT/checkpoints``). ``--resume`` continues the newest
complete checkpoint in ``OUT`` exactly as the uninterrupted run would have; its configuration comes from
the checkpoint: a larger ``--total-steps`` extends the run, any other training option that differs from the
checkpoint's is ignored, with one line saying so.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import io
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

import flax
import jax
import numpy as np
import optax
from tqdm import tqdm

from jaxmg import cli, outputs
from jaxmg.env.environment import EnvParams, load_env_config
from jaxmg.errors import UsageError
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, Case, load_case
from jaxmg.rl import message_privacy, options, privacy
from jaxmg.rl.options import ConfigError
from jaxmg.rl.trainer import (
    MODES,
    PRESET_FOLDER,
    PRESETS,
    IterationMetrics,
    TrainConfig,
    Trainer,
    TrainState,
    check_finite,
    check_solves,
    make_trainer,
    nonconverged_share,
)
from jaxmg.runs import checkpoint as ckpt

DESCRIPTION = (
    "Train the microgrid agents with FedSAC, decentralized or centralized SAC. A run's options are resolved from "
    "the defaults, then --preset (a file of jaxmg/rl/presets/) and --config FILE over it, then --mode, then the "
    "flags given; python -m pydoc train.fedsac tells the methods, the outputs and --resume."
)
CSV_FIELDS = ["iteration", "env_steps", "updates", "wall_s", "episodes", "nonconverged"]
INTEGER_FIELDS = frozenset({"iteration", "env_steps", "updates", "episodes"})
DEFAULT_MODE = "fed"
DEFAULT_PRESET = "robust"
# The headings of --help, in order; a TrainConfig option names its own (jaxmg.rl.options.option's group).
GROUPS = ("run", "method", "environment", "SAC", "robustness", "privacy", "messages", "vertical critic")
FLAGS = options.flags(TrainConfig)


def _shown_default(item: options.Declared) -> str:
    """The default of an option as ``--help`` shows it: the mode's or the presets' where they set it."""
    if item.path in MODES[DEFAULT_MODE]:
        return f"{MODES[DEFAULT_MODE][item.path]} by --mode {DEFAULT_MODE}"
    if any(item.path in values for values in PRESETS.values()):
        return "by --preset: " + ", ".join(f"{name} {values[item.path]}" for name, values in PRESETS.items())
    return f"{item.default}"


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(
        usage="python -m train.fedsac [--preset NAME] [--config FILE] [--mode NAME] [OPTION ...]",
        description=DESCRIPTION,
        allow_abbrev=False,
        formatter_class=argparse.HelpFormatter,
    )
    groups = {title: parser.add_argument_group(title) for title in GROUPS}
    run = groups["run"]
    run.add_argument(
        "--case", default=DEFAULT_ISLANDED_CASE, help=f"a case name or a case folder (default {DEFAULT_ISLANDED_CASE})"
    )
    run.add_argument(
        "--preset",
        choices=tuple(PRESETS),
        help=f"what the agents face and see, by name: a file of jaxmg/rl/presets/ (default {DEFAULT_PRESET})",
    )
    run.add_argument(
        "--config", type=Path, metavar="FILE", help="a TOML file of TrainConfig fields, over the preset's values"
    )
    run.add_argument(
        "--mode",
        choices=tuple(MODES),
        help=f"the paper's methods: learners, aggregator and twin fraction (default {DEFAULT_MODE})",
    )
    run.add_argument("--seed", type=int, default=0, metavar="S", help="the run's random seed (default 0)")
    run.add_argument("--out", type=Path, default=Path("ckpt"), help="output folder (default ckpt/)")
    run.add_argument("--resume", action="store_true", help="continue the newest checkpoint in --out")
    run.add_argument(
        "--chunk", type=cli.positive_int, default=50, metavar="N", help="iterations per jitted call and log row"
    )
    run.add_argument(
        "--checkpoint-every", type=cli.positive_int, default=500, metavar="N", help="iterations between checkpoints"
    )
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    options.add_flags(parser, TrainConfig, groups=groups, shown_default=_shown_default)
    groups["privacy"].add_argument(
        "--dp-delta",
        type=cli.positive_float,
        default=1e-5,
        metavar="X",
        help="the delta at which the run's epsilon is reported (default 1e-05)",
    )
    groups["messages"].add_argument(
        "--message-epsilon",
        type=cli.positive_float,
        metavar="E",
        help="the privacy budget of one reading over the whole training: sets --message-dp-noise-multiplier to "
        "the smallest noise that keeps it (at --dp-delta, with --message-dp-clip-norm)",
    )
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The flags, checked together (writing nothing); ``given`` holds the dests the command line set explicitly."""
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    flags = {token.split("=", 1)[0] for token in argv if token.startswith("--")}
    args.given = {a.dest for a in parser._actions if flags & set(a.option_strings)}
    config_from_args(args)
    cli.check_output_folder(args.out, "--out")
    return args


def file_values(args: argparse.Namespace) -> dict[str, Any]:
    """The options the preset (``--preset``, default robust) and the ``--config`` file over it set, by dotted
    path, each file checked (a bad key or value is one line naming the file, the key and the value)."""
    preset = PRESET_FOLDER / f"{getattr(args, 'preset', None) or DEFAULT_PRESET}.toml"
    values = options.from_toml(TrainConfig, preset.read_text(), preset)
    path = getattr(args, "config", None)
    if path is not None:
        try:
            text = path.read_text()
        except (OSError, ValueError) as error:  # ValueError: not UTF-8, or an embedded NUL in the name
            why = getattr(error, "strerror", None) or error
            raise UsageError(f"--config {path}: cannot read the file ({why})") from None
        values |= options.from_toml(TrainConfig, text, path)
    return values


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The run's TrainConfig: the fields' defaults with ``--mode fed``'s, the preset and ``--config`` file
    (:func:`file_values`), the ``--mode`` given and the flags given, each over the one before; a refused
    combination is a :class:`UsageError` naming the flags."""
    mode = getattr(args, "mode", None)
    values = {**MODES[DEFAULT_MODE], **file_values(args), **(MODES[mode] if mode else {})}
    try:
        config = options.build(TrainConfig, values | options.given_values(TrainConfig, args))
    except ConfigError as error:
        raise UsageError(error.naming(FLAGS)) from None
    return _with_message_epsilon(config, args)


def _with_message_epsilon(config: TrainConfig, args: argparse.Namespace) -> TrainConfig:
    """``config`` with the messages' noise that ``--message-epsilon`` asks for (none asked: ``config`` itself)."""
    epsilon = getattr(args, "message_epsilon", None)
    if epsilon is None:
        return config
    if "message_dp_noise_multiplier" in args.given:
        raise UsageError("--message-epsilon sets --message-dp-noise-multiplier: give one of them")
    if not config.message_dp_clip_norm > 0:
        raise UsageError("--message-epsilon needs a --message-dp-clip-norm (the noise is a multiple of it)")
    delta = getattr(args, "dp_delta", 1e-5)
    try:
        noise = message_privacy.noise_multiplier_for(epsilon, config.release_schedule, delta)
    except ValueError as error:
        raise UsageError(f"--message-epsilon {error}") from None
    return dataclasses.replace(config, message_dp_noise_multiplier=noise)


def resumed_config(saved: TrainConfig, args: argparse.Namespace) -> tuple[TrainConfig, list[str]]:
    """The checkpoint's config, extended by a larger explicit ``--total-steps``, and one note per option
    given (by its flag, ``--mode``, ``--preset`` or ``--config``) whose value differs from the checkpoint's and
    is therefore ignored."""
    requested = config_from_args(args)
    given = set(options.given_values(TrainConfig, args))
    given |= set(MODES[DEFAULT_MODE]) if "mode" in args.given else set()
    if "preset" in args.given or "config" in args.given:  # only an explicit --total-steps extends the run
        given |= set(file_values(args)) - {"total_env_steps"}
    old_values, new_values = options.values_of(saved), options.values_of(requested)
    notes = []
    for item in options.declared(TrainConfig):
        old, new = old_values[item.path], new_values[item.path]
        if item.path not in given or old == new:
            continue
        if item.path == "total_env_steps" and new > old:
            notes.append(
                f"note: {item.flag} {new} extends the run from {old} env-steps "
                f"(clipped double-Q now for the first {saved.twin_fraction:g} of the longer run's updates)"
            )
            # The replay buffer keeps its slots (its capacity follows the total for short runs).
            capacity = min(saved.buffer_size, max(old, saved.n_envs))
            saved = dataclasses.replace(saved, total_env_steps=new, buffer_size=capacity)
        else:
            notes.append(f"note: {item.flag} {new} ignored: the checkpoint's run has {old}")
    return saved, notes


def log_row(metrics: IterationMetrics, names: list[str], n_envs: int) -> dict[str, float]:
    finished = np.asarray(metrics.finished_return).sum(axis=0)
    episodes = int(np.asarray(metrics.finished_episodes).sum())
    row = {"episodes": episodes, "nonconverged": nonconverged_share(metrics, n_envs)}
    for k, name in enumerate(names):
        row[f"return_{name}"] = float(finished[k] / episodes) if episodes else float("nan")
        row[f"critic_loss_{name}"] = float(np.asarray(metrics.critic_loss)[-1, k])
        row[f"alpha_{name}"] = float(np.asarray(metrics.alpha)[-1, k])
    return row


def last_finite(shown: dict[str, float], row: dict[str, float]) -> dict[str, float]:
    """The progress bar's returns: each learner's newest finite mean return (a chunk in which no episode
    ended logs NaN, which would hide the last known value)."""
    return {n: row[f"return_{n}"] if np.isfinite(row[f"return_{n}"]) else old for n, old in shown.items()}


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: train(parse_args(argv)))


def train(args: argparse.Namespace) -> int:
    """Train as ``args`` ask, from scratch or (``--resume``) from the newest checkpoint in ``--out``, writing the
    run's record, progress log, TensorBoard events and checkpoints there."""
    out: Path = args.out
    if args.resume:
        ckpt.check_run_folder(out, "--out")
        cli.output_folder(out, "--out")  # claimed before the newest checkpoint is chosen
        ckpt.remove_unfinished(out)  # a killed save's temporary folder, even when nothing can be resumed
        start_step, case, source, config, seed = _resumed_run(args)
    else:
        start_step, case, source, config, seed = None, *_new_run(args)
    load_env_config(case)  # a bad environment file is reported before a folder is made for the run
    trainer, params = _trainer(case, config)
    if start_step is None:
        cli.output_folder(out, "--out")
        _refuse_checkpoints(out)  # again, now that the folder is this run's: another may have filled it meanwhile
    state = trainer.init(jax.random.key(seed), params)
    if start_step is not None:
        state = ckpt.restore(out, start_step, state)
        for moved in ckpt.set_aside_newer(out, start_step):
            print(f"note: moved the damaged checkpoint to {moved}", file=sys.stderr)
    record = _run_record(case, source, config, seed, args.dp_delta)
    outputs.write_json(out / "run.json", record)
    state, wall = _train_chunks(args, trainer, params, config, state, record)
    total = config.iterations
    print(
        f"trained {total} iterations ({total * config.n_envs} env-steps, {int(state.updates)} updates per agent)"
        f" in {wall:.0f} s of compute; checkpoint {out / 'checkpoints'}"
    )
    return 0


def _resumed_run(args: argparse.Namespace) -> tuple[int, Case, str | Path, TrainConfig, int]:
    """The newest checkpoint's step, case (the one given, checked against the record, or the recorded one),
    the case's source, config and seed; every option given that the checkpoint overrides is noted on stderr."""
    out: Path = args.out
    start_step, record = ckpt.latest_record(out, note=lambda line: print(f"{line}; resuming from it", file=sys.stderr))
    if "case" in args.given:
        source = args.case
        case = load_case(source)
        ckpt.check_record(record, case, out)
    else:
        source = record.get("case_folder", record["case"])
        case = ckpt.recorded_case(record, out)
    config, notes = resumed_config(ckpt.config_from_json(record["config"]), args)
    if "seed" in args.given and args.seed != record["seed"]:
        notes.append(f"note: --seed {args.seed} ignored: the checkpoint's run has {record['seed']}")
    for note in notes:
        print(note, file=sys.stderr)
    return start_step, case, source, config, record["seed"]


def _new_run(args: argparse.Namespace) -> tuple[Case, str | Path, TrainConfig, int]:
    """The case, its source, config and seed of a run from scratch (refused where ``--out`` holds checkpoints)."""
    _refuse_checkpoints(args.out)
    return load_case(args.case), args.case, config_from_args(args), args.seed


def _refuse_checkpoints(out: Path) -> None:
    if (out / "checkpoints").is_dir() and any((out / "checkpoints").iterdir()):
        raise UsageError(f"--out {out}: already holds checkpoints: pass --resume or another --out")


def _trainer(case: Case, config: TrainConfig) -> tuple[Trainer, EnvParams]:
    """The trainer of ``config`` on ``case``; a rule the case cannot serve is a :class:`UsageError` naming its flag."""
    try:
        return make_trainer(case, config)
    except ConfigError as error:  # a combination the case's reward cannot serve
        raise UsageError(error.naming(FLAGS)) from None
    except ValueError as error:
        # A rule that needs more learners than the case has, or a compromised owner it does not have.
        if not str(error).startswith(("aggregator ", "poisoned_owner ")):
            raise
        field, why = str(error).split(" ", 1)
        raise UsageError(f"{FLAGS[field]} {why}") from None


def _run_record(case: Case, source: str | Path, config: TrainConfig, seed: int, dp_delta: float) -> dict[str, Any]:
    """The run's ``run.json``: its case, config, seed and software, with the privacy it gives each owner when the
    owners' updates are noised (printed too)."""
    record = {
        **ckpt.case_record(case, source),
        "config": ckpt.config_to_json(config),
        "seed": seed,
        "git_revision": ckpt.git_revision(),
        "versions": {"jax": jax.__version__, "flax": flax.__version__, "optax": optax.__version__},
    }
    if config.dp_noise_multiplier > 0:
        rounds = config.aggregation_rounds
        record["privacy"] = {
            "unit": "owner",
            "rounds": rounds,
            "delta": dp_delta,
            "epsilon": privacy.epsilon(config.dp_noise_multiplier, rounds, dp_delta),
            "accountant": "dp_accounting RDP, self-composed Gaussian mechanism (jaxmg.rl.privacy)",
        }
        print(
            f"differential privacy per owner: epsilon {record['privacy']['epsilon']:.3g} at delta {dp_delta:g} "
            f"over {rounds} rounds"
        )
    if config.message_dp_noise_multiplier > 0:
        noise = config.message_dp_noise_multiplier
        record["message_privacy"] = {
            "unit": "one reading of one owner",
            "noise_multiplier": noise,
            "delta": dp_delta,
            "training_epsilon": message_privacy.training_epsilon(noise, config.release_schedule, dp_delta),
            "deployed_epsilon": message_privacy.deployed_epsilon(noise, dp_delta),
            "accountant": "dp_accounting RDP, Poisson-sampled Gaussian mechanism (jaxmg.rl.message_privacy)",
        }
        print(
            f"differential privacy of the messages, per reading: epsilon "
            f"{record['message_privacy']['training_epsilon']:.3g} over the training, "
            f"{record['message_privacy']['deployed_epsilon']:.3g} deployed, at delta {dp_delta:g} "
            f"(noise multiplier {noise:.3g})"
        )
    return record


def _train_chunks(
    args: argparse.Namespace,
    trainer: Trainer,
    params: EnvParams,
    config: TrainConfig,
    state: TrainState,
    record: dict[str, Any],
) -> tuple[TrainState, float]:
    """Train from ``state``'s iteration to the config's last, ``--chunk`` iterations per compiled call: log each
    chunk (progress.csv, TensorBoard, the progress bar) and checkpoint every ``--checkpoint-every``. The final
    state and the compute time of the whole run (a resumed run's earlier time included)."""
    out: Path = args.out
    checkpoints = ckpt.manager(out)

    from tensorboardX import SummaryWriter

    names = list(trainer.learner_names)
    first = int(state.iteration)
    rows = _read_rows(out / "progress.csv", until=first)
    wall = rows[-1]["wall_s"] if rows else 0.0
    writer = SummaryWriter(str(out / "tb"), purge_step=first if first else None)
    fields = CSV_FIELDS + [f"{kind}_{n}" for n in names for kind in ("return", "critic_loss", "alpha")]
    run = jax.jit(trainer.run, static_argnums=2, donate_argnums=0)
    total = config.iterations
    shown = {n: math.nan for n in names}
    description = f"{config.learners}+{config.aggregator} x{config.n_envs} envs"
    log = out / "progress.csv"
    iteration = first
    try:
        _rewrite_rows(log, fields, rows)  # the resumed run's rows up to its checkpoint, whole, then appended to
        with (
            log.open("a", newline="") as handle,
            tqdm(total=total, initial=first, unit="it", disable=args.quiet, desc=description) as bar,
        ):
            table = csv.DictWriter(handle, fieldnames=fields, restval="")
            while iteration < total:
                n = min(args.chunk, total - iteration, args.checkpoint_every - iteration % args.checkpoint_every)
                tick = time.perf_counter()
                state, metrics = run(state, params, n)
                iteration = int(state.iteration)
                wall += time.perf_counter() - tick
                row = {
                    "iteration": iteration,
                    "env_steps": iteration * config.n_envs,
                    "updates": int(state.updates),
                    "wall_s": round(wall, 3),
                    **log_row(metrics, names, config.n_envs),
                }
                _write_row(table, handle, writer, row)
                check_solves(row["nonconverged"], config, iteration)
                check_finite(metrics, iteration, names)
                bar.update(n)
                shown = last_finite(shown, row)
                bar.set_postfix({f"R {n_}": f"{shown[n_]:.2f}" for n_ in names})
                if iteration % args.checkpoint_every == 0 or iteration == total:
                    ckpt.save(checkpoints, state, {**record, "iteration": iteration})
    except (OSError, outputs.OutputError) as error:
        raise outputs.OutputError(_what_is_left(out, error, iteration)) from None
    finally:
        with contextlib.suppress(OSError, ValueError):  # a full disk: the events already written stay
            writer.close()
        checkpoints.close()
    return state, wall


def _what_is_left(out: Path, error: Exception, iteration: int) -> str:
    """The one line for a write that failed at ``iteration``: what failed, and what of the run is intact."""
    why = (
        f"{error}"
        if isinstance(error, outputs.OutputError)
        else f"{error.filename or out}: "
        + (outputs.describe_os_error(error) if isinstance(error, OSError) else str(error))
    )
    try:
        step = ckpt.intact_step(out, note=lambda _: None)
        kept = f"checkpoint {step} is intact: --resume continues from it once the cause is fixed"
    except ckpt.CheckpointError:
        kept = "no checkpoint was completed: the run has to start again"
    return f"--out {out}: stopped at iteration {iteration}: {why}; {kept}"


def _rewrite_rows(path: Path, fields: list[str], rows: list[dict[str, float]]) -> None:
    """``progress.csv`` anew, holding its header and ``rows``, written whole (:func:`jaxmg.outputs.write_text`)."""
    text = io.StringIO()
    table = csv.DictWriter(text, fieldnames=fields, restval="", lineterminator="\n")
    table.writeheader()
    table.writerows([{k: r.get(k, "") for k in fields} for r in rows])
    outputs.write_text(path, text.getvalue())


def _write_row(table: csv.DictWriter, handle: TextIO, writer: Any, row: dict[str, float]) -> None:
    """One chunk's row to progress.csv (flushed) and its finite values to TensorBoard, at its iteration."""
    table.writerow(row)
    handle.flush()
    for key, value in row.items():
        if key not in ("iteration", "episodes") and np.isfinite(value):
            writer.add_scalar(
                key.replace("_", "/", 1) if key.startswith(("return", "critic", "alpha")) else key,
                value,
                row["iteration"],
            )


def _read_rows(path: Path, until: int) -> list[dict[str, float]]:
    """The log rows of a resumed run up to its checkpoint (rows written after it are dropped, and so is a row
    that a kill or a full disk cut short); the counters stay integers."""
    if until == 0 or not path.is_file():
        return []
    rows = []
    with path.open(newline="") as handle:
        for row in csv.DictReader(handle):
            if None in row or None in row.values() or not row.get("iteration"):
                continue  # cut short
            try:
                values = {k: int(v) if k in INTEGER_FIELDS else float(v) for k, v in row.items() if v != ""}
            except ValueError:
                continue  # cut inside a number
            if values["iteration"] <= until:
                rows.append(values)
    return rows


if __name__ == "__main__":
    sys.exit(main())
