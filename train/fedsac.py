"""Train the microgrid agents with FedSAC (or decentralized / centralized SAC) on the JAX environment.

    python -m train.fedsac --n-envs 256 [--preset robust|paper] [--learners per_agent|central] [--aggregator NAME]
                           [--fed-start 100] [--fed-every 10] [--twin-fraction 0.5]
                           [--total-steps N] [--seed S] [--out ckpt/] [--resume]
                           [--adversarial-sensor PU [--adversarial-weight W]]
                           [--poisoning sign_flip|gaussian|stale|normalized [--poisoned-owner K]]
                           [--dp-clip-norm C [--dp-noise-multiplier Z] [--dp-delta D]]

A method is a choice of learners (one per microgrid, or one central learner on everything) and of the
aggregator that combines the per-agent critics after ``--fed-start`` updates and every ``--fed-every``
updates; clipped double-Q serves the first ``--twin-fraction`` of the updates. ``--mode`` names the paper's
methods (explicit flags override its values):

    --mode fed            = --learners per_agent --aggregator mean --twin-fraction 0.5 (the default)
    --mode decentralized  = --learners per_agent --aggregator none --twin-fraction 1
    --mode centralized    = --learners central   --aggregator none --twin-fraction 1

What the agents face and see is a second, orthogonal choice, ``--preset`` (explicit flags override it):

    --preset robust  = --action-mode incremental --observation-scaling band --tracking-weight 10 --randomize
                       --no-actor-sees-correction --observation-history 3 --benign-episodes --arming-level 0.006
                       --total-steps 150000
                       (the default: randomised attacks, faults and benign episodes, see jaxmg.env.training)
    --preset paper   = --action-mode absolute --observation-scaling running --tracking-weight 0 --no-randomize
                       --actor-sees-correction --observation-history 1 --no-benign-episodes --arming-level 0
                       --total-steps 1000000
                       (the paper's pool in a fault-free grid)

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

Hyper-parameters, reward variants and training lengths are chosen on training draws with
``python -m evaluate.selection`` (never on the test families of ``evaluate.benchmark``).

The collect + update loop runs ``--chunk`` iterations per jitted call (one iteration = one step of every
environment + ``--updates-per-iteration`` gradient steps of every agent). After each chunk it logs the
agents' mean episode returns, losses and the share of solves that did not converge to ``OUT/progress.csv``
and to TensorBoard (``OUT/tb``); past ``--max-nonconverged`` of them it stops. Every ``--checkpoint-every``
iterations it saves the whole train state (orbax, ``OUT/checkpoints``). ``--resume`` continues the newest
complete checkpoint in ``OUT`` exactly as the uninterrupted run would have; its configuration comes from
the checkpoint: a larger ``--total-steps`` extends the run, any other training flag that differs from the
checkpoint's is ignored, with one line saying so.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import re
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import flax
import jax
import numpy as np
import optax
from tqdm import tqdm

from jaxmg import cli
from jaxmg.env.environment import ACTION_MODES, load_env_config
from jaxmg.errors import UsageError
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, load_case
from jaxmg.rl import privacy
from jaxmg.rl.aggregators import AGGREGATORS
from jaxmg.rl.poisoning import POISONINGS
from jaxmg.rl.sac import SACConfig
from jaxmg.rl.trainer import (
    LEARNERS,
    MODES,
    OBSERVATION_SCALINGS,
    PRESETS,
    IterationMetrics,
    TrainConfig,
    check_solves,
    make_trainer,
    nonconverged_share,
)
from jaxmg.runs import checkpoint as ckpt

CSV_FIELDS = ["iteration", "env_steps", "updates", "wall_s", "episodes", "nonconverged"]
DEFAULT_MODE = "fed"
DEFAULT_PRESET = "robust"

# argparse dest -> TrainConfig field ("sac.x" for SACConfig's): the flags a checkpoint's config answers.
CONFIG_FLAGS = {
    "learners": "learners",
    "aggregator": "aggregator",
    "n_envs": "n_envs",
    "total_steps": "total_env_steps",
    "updates_per_iteration": "updates_per_iteration",
    "random_steps": "random_env_steps",
    "buffer_size": "buffer_size",
    "fed_start": "fed_start",
    "fed_every": "fed_every",
    "twin_fraction": "twin_fraction",
    "max_nonconverged": "max_nonconverged_fraction",
    "action_mode": "action_mode",
    "observation_scaling": "observation_scaling",
    "reward_margin": "reward_margin",
    "tracking_weight": "tracking_weight",
    "actor_sees_correction": "actor_sees_correction",
    "observation_history": "observation_history",
    "randomize": "randomize",
    "benign_episodes": "benign_episodes",
    "arming_level": "arming_level",
    "adversarial_sensor": "adversarial_sensor_pu",
    "adversarial_weight": "adversarial_weight",
    "poisoning": "poisoning",
    "poisoned_owner": "poisoned_owner",
    "dp_clip_norm": "dp_clip_norm",
    "dp_noise_multiplier": "dp_noise_multiplier",
    "batch_size": "sac.batch_size",
    "learning_rate": "sac.learning_rate",
    "initial_alpha": "sac.initial_alpha",
}


def fraction(text: str) -> float:
    """An argparse type: a number in [0, 1]."""
    value = cli.finite_float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text!r}")
    return value


def margin(text: str) -> float:
    """An argparse type: a voltage deviation in [0, 0.01) pu (inside the +-1 % band: a margin, an alarm level)."""
    value = cli.finite_float(text)
    if not 0.0 <= value < 0.01:
        raise argparse.ArgumentTypeError(f"must be in [0, 0.01) pu, got {text!r}")
    return value


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__, allow_abbrev=False)
    parser.add_argument(
        "--case", default=DEFAULT_ISLANDED_CASE, help=f"a case name or a case folder (default {DEFAULT_ISLANDED_CASE})"
    )
    parser.add_argument("--n-envs", type=cli.positive_int, default=256, help="environments stepped together")
    parser.add_argument("--mode", choices=tuple(MODES), help="the paper's methods by name (default fed)")
    parser.add_argument("--learners", choices=LEARNERS, help="one learner per microgrid, or one central learner")
    parser.add_argument("--aggregator", choices=tuple(AGGREGATORS), help="how the per-agent critics are combined")
    parser.add_argument(
        "--preset", choices=tuple(PRESETS), help=f"what the agents face and see, by name (default {DEFAULT_PRESET})"
    )
    parser.add_argument("--action-mode", choices=ACTION_MODES, help="absolute corrections or increments of them")
    parser.add_argument("--observation-scaling", choices=OBSERVATION_SCALINGS, help="running statistics or the band")
    parser.add_argument("--reward-margin", type=margin, help="pu by which the training reward's band is narrower")
    parser.add_argument(
        "--tracking-weight", type=cli.non_negative_float, help="per pu: training penalty on deviations inside the band"
    )
    parser.add_argument(
        "--actor-sees-correction",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="whether the actor observes its previous correction (the critics always do)",
    )
    parser.add_argument(
        "--observation-history", type=cli.positive_int, help="voltage readings per observation (robust 3, paper 1)"
    )
    parser.add_argument(
        "--randomize",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="train on the case's training families and fault ranges",
    )
    parser.add_argument(
        "--benign-episodes",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="with --randomize, also the unattacked episodes and benign events of [training_events]",
    )
    parser.add_argument(
        "--arming-level",
        type=margin,
        help="pu: the owners' voltage alarm the trained agents are deployed behind (0: off; robust 0.006, paper 0)",
    )
    parser.add_argument(
        "--adversarial-sensor",
        type=margin,
        default=0.0,
        help="pu: adversarial training against false data of this size on every reading (0: off)",
    )
    parser.add_argument(
        "--adversarial-weight", type=cli.non_negative_float, default=1.0, help="weight of that penalty (default 1)"
    )
    parser.add_argument(
        "--poisoning",
        choices=POISONINGS,
        default="none",
        help="what a compromised owner sends to every aggregation in place of its critic (jaxmg.rl.poisoning)",
    )
    parser.add_argument(
        "--poisoned-owner", type=cli.non_negative_int, default=0, help="the compromised owner's index (default 0)"
    )
    parser.add_argument(
        "--dp-clip-norm",
        type=cli.non_negative_float,
        default=0.0,
        help="differential privacy: every owner's critic update clipped to this L2 norm (0: off)",
    )
    parser.add_argument(
        "--dp-noise-multiplier",
        type=cli.non_negative_float,
        default=0.0,
        help="Gaussian noise on the sum of the clipped updates, in units of --dp-clip-norm (0: none)",
    )
    parser.add_argument(
        "--dp-delta", type=cli.positive_float, default=1e-5, help="the delta at which the run's epsilon is reported"
    )
    parser.add_argument("--fed-start", type=cli.non_negative_int, default=100, help="updates before aggregating")
    parser.add_argument("--fed-every", type=cli.positive_int, default=10, help="updates between aggregations")
    parser.add_argument("--twin-fraction", type=fraction, help="share of the updates with clipped double-Q")
    parser.add_argument(
        "--total-steps",
        type=cli.positive_int,
        help="env-steps over all envs (default: the preset's; robust 150k, paper 1M)",
    )
    parser.add_argument("--updates-per-iteration", type=cli.positive_int, default=4, help="gradient steps per it")
    parser.add_argument("--random-steps", type=cli.non_negative_int, default=10_240, help="uniform-action steps first")
    parser.add_argument("--buffer-size", type=cli.positive_int, default=1_000_000)
    parser.add_argument("--batch-size", type=cli.positive_int, default=256)
    parser.add_argument("--learning-rate", type=cli.positive_float, default=3e-4)
    parser.add_argument("--initial-alpha", type=cli.positive_float, default=1.0)
    parser.add_argument(
        "--max-nonconverged", type=fraction, default=0.01, help="share of failed solves in a chunk that stops training"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("ckpt"), help="output folder (default ckpt/)")
    parser.add_argument("--resume", action="store_true", help="continue the newest checkpoint in --out")
    parser.add_argument("--chunk", type=cli.positive_int, default=50, help="iterations per jitted call and log row")
    parser.add_argument("--checkpoint-every", type=cli.positive_int, default=500, help="iterations between checkpoints")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The flags, checked together (writing nothing); ``given`` holds the dests the command line set explicitly."""
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    flags = {token.split("=", 1)[0] for token in argv if token.startswith("--")}
    args.given = {a.dest for a in parser._actions if flags & set(a.option_strings)}
    resolve_total_steps(args)
    if args.total_steps < args.n_envs:
        parser.error(f"--total-steps {args.total_steps}: less than one step of the --n-envs {args.n_envs} environments")
    if args.adversarial_sensor > 0:
        scaling = args.observation_scaling or PRESETS[args.preset or DEFAULT_PRESET]["observation_scaling"]
        if scaling != "band":
            parser.error(f"--adversarial-sensor needs --observation-scaling band (the preset's is {scaling!r})")
    try:
        config_from_args(args)
    except ValueError as error:  # named by the config's fields: say the flags
        flags = {path: f"--{dest.replace('_', '-')}" for dest, path in CONFIG_FLAGS.items() if "_" in path}
        parser.error(re.sub(r"\b\w+_\w+\b", lambda word: flags.get(word[0], word[0]), str(error)))
    cli.check_output_folder(args.out, "--out")
    return args


def resolve_total_steps(args: argparse.Namespace) -> None:
    """``--total-steps`` left out: the preset's training length (chosen on training draws, ``evaluate.selection``)."""
    if args.total_steps is None:
        args.total_steps = PRESETS[args.preset or DEFAULT_PRESET]["total_env_steps"]


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    chosen = {}
    for preset in (MODES[args.mode or DEFAULT_MODE], PRESETS[args.preset or DEFAULT_PRESET]):
        chosen |= {k: preset[k] if getattr(args, k, None) is None else getattr(args, k) for k in preset}
    chosen.pop("total_env_steps", None)  # the flag is --total-steps (resolve_total_steps)
    return TrainConfig(
        **chosen,
        n_envs=args.n_envs,
        total_env_steps=args.total_steps,
        updates_per_iteration=args.updates_per_iteration,
        random_env_steps=args.random_steps,
        buffer_size=args.buffer_size,
        fed_start=args.fed_start,
        fed_every=args.fed_every,
        max_nonconverged_fraction=args.max_nonconverged,
        adversarial_sensor_pu=args.adversarial_sensor,
        adversarial_weight=args.adversarial_weight,
        poisoning=args.poisoning,
        poisoned_owner=args.poisoned_owner,
        dp_clip_norm=args.dp_clip_norm,
        dp_noise_multiplier=args.dp_noise_multiplier,
        sac=SACConfig(batch_size=args.batch_size, learning_rate=args.learning_rate, initial_alpha=args.initial_alpha),
    )


def _field(config: TrainConfig, path: str) -> Any:
    value: Any = config
    for name in path.split("."):
        value = getattr(value, name)
    return value


def resumed_config(saved: TrainConfig, args: argparse.Namespace) -> tuple[TrainConfig, list[str]]:
    """The checkpoint's config, extended by a larger explicit ``--total-steps``, and one note per explicit
    flag whose value differs from the checkpoint's and is therefore ignored."""
    requested = config_from_args(args)
    given = set(args.given) | ({"learners", "aggregator", "twin_fraction"} if "mode" in args.given else set())
    given |= set(PRESETS[DEFAULT_PRESET]) if "preset" in args.given else set()
    notes = []
    for dest, path in CONFIG_FLAGS.items():
        old, new = _field(saved, path), _field(requested, path)
        if dest not in given or old == new:
            continue
        if dest == "total_steps" and new > old:
            notes.append(
                f"note: --total-steps {new} extends the run from {old} env-steps "
                f"(clipped double-Q now for the first {saved.twin_fraction:g} of the longer run's updates)"
            )
            # The replay buffer keeps its slots (its capacity follows the total for short runs).
            capacity = min(saved.buffer_size, max(old, saved.n_envs))
            saved = dataclasses.replace(saved, total_env_steps=new, buffer_size=capacity)
        else:
            notes.append(f"note: --{dest.replace('_', '-')} {new} ignored: the checkpoint's run has {old}")
    return saved, notes


def log_row(metrics: IterationMetrics, names: list[str], n_envs: int) -> dict[str, float]:
    finished = np.asarray(metrics.finished_return).sum(axis=0)
    episodes = float(np.asarray(metrics.finished_episodes).sum())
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
    out: Path = args.out
    start_step = None
    if args.resume:
        start_step, record = ckpt.latest_record(out)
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
        seed = record["seed"]
    else:
        if (out / "checkpoints").is_dir() and any((out / "checkpoints").iterdir()):
            raise UsageError(f"--out {out}: already holds checkpoints: pass --resume or another --out")
        source = args.case
        case = load_case(source)
        config, seed = config_from_args(args), args.seed
    load_env_config(case)  # a bad environment file is reported before a folder is made for the run
    try:
        trainer, params = make_trainer(case, config)
    except ValueError as error:
        # A rule that needs more learners than the case has, or a compromised owner it does not have.
        if not str(error).startswith(("aggregator ", "poisoned_owner ")):
            raise
        raise UsageError(f"--{str(error).replace('poisoned_owner', 'poisoned-owner', 1)}") from None
    cli.output_folder(out, "--out")
    env = trainer.env
    names = list(env.microgrid_names) if trainer.n_learners > 1 else ["central"]
    state = trainer.init(jax.random.key(seed), params)
    if start_step is not None:
        state = ckpt.restore(out, start_step, state)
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
            "delta": args.dp_delta,
            "epsilon": privacy.epsilon(config.dp_noise_multiplier, rounds, args.dp_delta),
            "accountant": "dp_accounting RDP, self-composed Gaussian mechanism (jaxmg.rl.privacy)",
        }
        print(
            f"differential privacy per owner: epsilon {record['privacy']['epsilon']:.3g} at delta {args.dp_delta:g} "
            f"over {rounds} rounds"
        )
    ckpt.write_json(out / "run.json", record)
    checkpoints = ckpt.manager(out)

    from tensorboardX import SummaryWriter

    first = int(state.iteration)
    rows = _read_rows(out / "progress.csv", until=first)
    wall = rows[-1]["wall_s"] if rows else 0.0
    writer = SummaryWriter(str(out / "tb"), purge_step=first if first else None)
    fields = CSV_FIELDS + [f"{kind}_{n}" for n in names for kind in ("return", "critic_loss", "alpha")]
    run = jax.jit(trainer.run, static_argnums=2, donate_argnums=0)
    total = config.iterations
    shown = {n: math.nan for n in names}
    description = f"{config.learners}+{config.aggregator} x{config.n_envs} envs"
    try:
        with (
            (out / "progress.csv").open("w", newline="") as handle,
            tqdm(total=total, initial=first, unit="it", disable=args.quiet, desc=description) as bar,
        ):
            table = csv.DictWriter(handle, fieldnames=fields, restval="")
            table.writeheader()
            table.writerows([{k: r.get(k, "") for k in fields} for r in rows])
            iteration = first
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
                table.writerow(row)
                handle.flush()
                for key, value in row.items():
                    if key not in ("iteration", "episodes") and np.isfinite(value):
                        writer.add_scalar(
                            key.replace("_", "/", 1) if key.startswith(("return", "critic", "alpha")) else key,
                            value,
                            iteration,
                        )
                check_solves(row["nonconverged"], config, iteration)
                bar.update(n)
                shown = last_finite(shown, row)
                bar.set_postfix({f"R {n_}": f"{shown[n_]:.2f}" for n_ in names})
                if iteration % args.checkpoint_every == 0 or iteration == total:
                    ckpt.save(checkpoints, state, {**record, "iteration": iteration})
    finally:
        writer.close()
        checkpoints.close()
    print(
        f"trained {total} iterations ({total * config.n_envs} env-steps, {int(state.updates)} updates per agent)"
        f" in {wall:.0f} s of compute; checkpoint {out / 'checkpoints'}"
    )
    return 0


def _read_rows(path: Path, until: int) -> list[dict[str, float]]:
    """The log rows of a resumed run up to its checkpoint (rows written after it are dropped)."""
    if until == 0 or not path.is_file():
        return []
    with path.open() as handle:
        rows = [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(handle)]
    return [r for r in rows if r["iteration"] <= until]


if __name__ == "__main__":
    sys.exit(main())
