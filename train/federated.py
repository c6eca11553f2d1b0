"""FedSAC with every microgrid owner in its own process: the grid over HELICS, the critics over Flower.

    python -m train.federated --owners 3 --aggregator mean|median|trimmed|krum|secagg [--total-steps N]
                              [--n-envs 256] [--seed S] [any train.fedsac training flag] --out ckpt/
                              [--checkpoint-every 50] [--resume]

starts on loopback a HELICS broker, the grid process (every environment, vmapped and jitted, publishing each
owner's observations, rewards and terminations and applying its actions), one process per owner (its own
actor, critics, replay buffer and statistics, jitted locally) and a Flower server that aggregates the critics
on the FedSAC schedule (``--fed-start``, ``--fed-every``); see ``jaxmg.federation``. ``secagg`` masks every
critic (pairwise masks from an X25519 key agreement between the owners); the server only sees their sum.
Krum needs at least five owners, so it is refused for the three-microgrid case.

When every process has finished, ``OUT`` holds a run folder like ``train.fedsac``'s (``run.json``,
``checkpoints``: the owners' actors and statistics, assembled for evaluation and replay, so
``python -m evaluate.policy --policy OUT`` and ``python -m validate.gridlabd replay --policy OUT`` read it unchanged),
``owners/`` (each owner's own file and its timings), ``aggregation.jsonl`` (the server's per-round latency)
and ``processes/`` (every process's log and PID). Every process is killed on success, failure, timeout,
Ctrl-C, SIGHUP and SIGTERM, and by the kernel if this program is killed outright; if one process dies, the run
stops: the others are killed and the command names the one that failed. Every ``--checkpoint-every``
aggregations each owner saves its own state (``owners/<microgrid>/aggregation_<n>.msgpack``: actor, critics,
optimizers, replay buffer, statistics, key, and where it stands) and asks the grid to save its own before it
steps the iteration they stand at (``grid/iteration_<i>.msgpack``); ``--resume`` goes on from the newest
aggregation every process saved, exactly as the uninterrupted run would have (the same flags; the secure
aggregation's keys are agreed again, and its sums do not depend on them).

On several machines, start each part with ``--role`` and the same training flags:

    helics_broker -f 4 --coretype=zmq --interface=tcp://0.0.0.0 --port=23405        # machine A
    python -m train.federated --role server --server 0.0.0.0:8080 --out run/         # machine A
    python -m train.federated --role grid --broker tcp://A:23405 --interface tcp://A_IP --out run/
    python -m train.federated --role owner --owner K --broker tcp://A:23405 --server A:8080 \\
                              --interface tcp://THIS_IP --out run/                    # owner K's machine
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
from tqdm import tqdm

from jaxmg import cli, outputs
from jaxmg.errors import RunError, UsageError
from jaxmg.federation.server import FEDERATED_AGGREGATORS
from jaxmg.grid.case import load_case
from jaxmg.processes import ProcessGroup, broker_executable, free_port, interrupt_on_termination
from jaxmg.rl import options
from jaxmg.rl.normalization import RunningStats
from jaxmg.rl.trainer import TrainConfig, Trainer, make_trainer
from jaxmg.runs import checkpoint as ckpt
from train import fedsac

ROLES = ("all", "grid", "owner", "server")
NOT_FORWARDED = {
    "help",
    "mode",
    "learners",
    "aggregator",
    "out",
    "resume",
    "checkpoint_every",
    "poisoning",
    "poisoned_owner",
    "dp_clip_norm",
    "dp_noise_multiplier",
    "dp_delta",
}
HELICS_TIMEOUT_S = 120.0


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    for action in fedsac.build_parser()._actions:
        if action.dest not in NOT_FORWARDED:
            parser._add_action(action)
    parser.add_argument("--owners", type=cli.positive_int, required=True, help="owners (the case's microgrids)")
    options.add_flags(
        parser, TrainConfig, paths=("aggregator",), aggregator={"choices": FEDERATED_AGGREGATORS, "default": "mean"}
    )
    parser.add_argument("--out", type=Path, required=True, help="the run folder")
    parser.add_argument("--role", choices=ROLES, default="all", help="all (on loopback) or one part of the run")
    parser.add_argument("--owner", type=cli.non_negative_int, help="with --role owner: which owner (0-based)")
    parser.add_argument("--broker", help="HELICS broker address, tcp://HOST:PORT (--role grid, owner)")
    parser.add_argument("--server", help="Flower server address, HOST:PORT (--role server binds it)")
    parser.add_argument("--interface", default="tcp://127.0.0.1", help="this machine's HELICS interface")
    parser.add_argument(
        "--timeout-s", type=cli.positive_float, default=3600.0, help="the whole run's time limit (--role all)"
    )
    parser.add_argument(
        "--checkpoint-every", type=cli.positive_int, default=50, help="aggregations between the processes' snapshots"
    )
    parser.add_argument("--resume", action="store_true", help="go on from the run's newest complete snapshot")
    parser.add_argument("--resume-aggregation", type=cli.non_negative_int, help=argparse.SUPPRESS)
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = argv
    if args.role != "grid":  # the grid process speaks HELICS alone; the server and the owners speak Flower
        cli.require_extra("train.federated", "federated", ("flwr",))
    run_config(args)
    if args.role == "owner" and args.owner is None:
        raise UsageError("--role owner needs --owner K")
    if args.role in ("grid", "owner") and not args.broker:
        raise UsageError(f"--role {args.role} needs --broker tcp://HOST:PORT")
    if args.role in ("owner", "server") and not args.server:
        raise UsageError(f"--role {args.role} needs --server HOST:PORT")
    if args.role == "all" and not args.resume:
        cli.check_output_folder(args.out, "--out")
        if (args.out / "run.json").exists():
            raise UsageError(f"--out {args.out}: already holds a run: pass --resume or another --out")
    if args.resume and args.role == "all" and not (args.out / "run.json").is_file():
        raise UsageError(f"--resume: {args.out / 'run.json'} not found: no run to resume there")
    return args


def run_config(args: argparse.Namespace) -> TrainConfig:
    """The owners' TrainConfig: ``train.fedsac``'s of the same flags, in the FedSAC mode without poisoning or
    differential privacy."""
    run_args = argparse.Namespace(
        **{
            **vars(args),
            "mode": "fed",
            "learners": None,
            "poisoning": "none",
            "poisoned_owner": 0,
            "dp_clip_norm": 0.0,
            "dp_noise_multiplier": 0.0,
        }
    )
    return fedsac.config_from_args(run_args)


def trainer_of(args: argparse.Namespace) -> tuple[object, Trainer, object]:
    """The case, the trainer the run's processes share, and the env's parameters (checked: owners, rule)."""
    case = load_case(args.case)
    owners = len(case.microgrid_names)
    if args.owners != owners:
        raise UsageError(f"--owners {args.owners}: case {case.name} has {owners} microgrids, one owner each")
    if args.aggregator == "krum" and owners < 5:
        raise UsageError(
            f"--aggregator krum needs at least 5 owners against one poisoned, case {case.name} has {owners}"
        )
    trainer, params = make_trainer(case, run_config(args))
    if trainer.messaging:
        raise UsageError(
            f"--message-size {trainer.config.message_size}: the owners' processes do not exchange messages; "
            "train a communicating policy in one process (python -m train.fedsac --message-size N)"
        )
    if trainer.vertical:
        raise UsageError(
            f"--vertical-embedding {trainer.config.vertical_embedding}: the owners' processes do not exchange "
            "embeddings; train a vertical critic in one process (python -m train.fedsac --vertical-embedding N)"
        )
    if trainer.adversary is not None:
        raise UsageError(
            f"--adversarial-attacks {trainer.config.adversarial_attacks}: the owners' processes do not search "
            "attacks against the joint policy; train against them in one process (python -m train.fedsac)"
        )
    if args.owner is not None and args.owner >= owners:
        raise UsageError(f"--owner {args.owner}: case {case.name} has {owners} owners")
    return case, trainer, params


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: work(parse_args(argv)))


def work(args: argparse.Namespace) -> int:
    case, trainer, params = trainer_of(args)
    out = args.out
    if args.role == "all":
        return orchestrate(args, case, trainer, params)
    out.mkdir(parents=True, exist_ok=True)
    aggregations = trainer.config.aggregation_rounds
    first = args.resume_aggregation
    if args.role == "server":
        from jaxmg.federation.server import serve

        serve(args.server, args.aggregator, trainer.env.n_agents, aggregations, out / "aggregation.jsonl", first or 0)
    elif args.role == "grid":
        from jaxmg.federation.grid import run_grid

        iteration = None if first is None else resume_point(out, trainer, first)
        run_grid(trainer, params, args.seed, args.broker, HELICS_TIMEOUT_S, out, args.interface, iteration)
    else:
        from jaxmg.federation.owner import run_owner

        run_owner(
            trainer,
            params,
            args.owner,
            args.seed,
            args.aggregator,
            args.broker,
            args.server,
            HELICS_TIMEOUT_S,
            out,
            args.interface,
            args.checkpoint_every,
            first,
        )
    return 0


def orchestrate(args: argparse.Namespace, case, trainer: Trainer, params) -> int:
    config = trainer.config
    owners = trainer.env.n_agents
    out = cli.output_folder(args.out, "--out")
    record = {
        **ckpt.case_record(case, args.case),
        "config": ckpt.config_to_json(config),
        "seed": args.seed,
        "git_revision": ckpt.git_revision(),
        "federated": {"owners": owners, "aggregator": args.aggregator, "aggregations": config.aggregation_rounds},
    }
    resumed: list[str] = []
    if args.resume:
        saved = json.loads((out / "run.json").read_text())
        for name in ("config", "seed", "federated"):
            if saved.get(name) != json.loads(json.dumps(record[name])):  # as JSON: tuples read back as lists
                raise UsageError(f"--resume: the flags give another {name} than {out / 'run.json'}'s: pass the run's")
        first = latest_snapshot(out, trainer)
        if first is None:
            raise UsageError(f"--resume: {out} holds no complete snapshot (every owner's and the grid's)")
        resumed = ["--resume-aggregation", str(first)]
        print(f"resuming at aggregation {first} (iteration {resume_point(out, trainer, first)})", flush=True)
    else:
        outputs.write_json(out / "run.json", record)
    interrupt_on_termination()
    port, flower = free_port(), free_port()
    broker, server = f"tcp://127.0.0.1:{port}", f"127.0.0.1:{flower}"
    own = [sys.executable, "-m", "train.federated", *(a for a in args.argv if a != "--resume"), *resumed]
    start = time.perf_counter()
    with ProcessGroup(out / "processes") as group:
        group.start(
            "broker",
            [
                broker_executable(),
                "-f",
                str(owners + 1),
                "--coretype=zmq",
                "--local_interface=tcp://127.0.0.1",
                f"--port={port}",
                f"--timeout={HELICS_TIMEOUT_S:g}s",
            ],
        )
        group.start("server", [*own, "--role", "server", "--server", server])
        group.start("grid", [*own, "--role", "grid", "--broker", broker])
        for owner in range(owners):
            name = trainer.env.microgrid_names[owner]
            group.start(
                f"owner_{name}",
                [*own, "--role", "owner", "--owner", str(owner), "--broker", broker, "--server", server],
            )
        parts = [name for name in group.processes if name != "broker"]
        with tqdm(total=config.iterations, unit="it", disable=args.quiet, desc=f"federated {args.aggregator}") as bar:
            while True:
                if any(group.processes[name].poll() not in (None, 0) for name in parts):
                    time.sleep(1.0)  # the others a failure brings down report theirs too
                    failed = [
                        (n, group.processes[n].poll()) for n in parts if group.processes[n].poll() not in (None, 0)
                    ]
                    said = "; ".join(
                        f"the {n} process exited with {code} ({_last_line(group, n)})" for n, code in failed
                    )
                    raise RunError(f"{said}: the run stopped, every other process was killed")
                if all(group.processes[name].poll() == 0 for name in parts):
                    break
                if time.perf_counter() - start > args.timeout_s:
                    raise RunError(f"the run passed --timeout-s {args.timeout_s:g}: every process was killed")
                bar.update(_progress(out / "processes" / "grid.log") - bar.n)
                time.sleep(0.5)
            bar.update(config.iterations - bar.n)
    wall = time.perf_counter() - start
    assemble_checkpoint(out, trainer, params, record, args.seed)
    timings = [json.loads((out / "owners" / f"{n}.json").read_text()) for n in trainer.env.microgrid_names]
    waiting = max(t["waiting_on_aggregation_s"] for t in timings)
    print(
        f"federated run of {owners} owners ({args.aggregator}) in {wall:.0f} s; the owners waited on "
        f"{config.aggregation_rounds} aggregations for at most {waiting:.1f} s ({waiting / wall:.1%}); "
        f"checkpoint {out / 'checkpoints'}"
    )
    return 0


def resume_point(out: Path, trainer: Trainer, aggregation: int) -> int:
    """The grid iteration at which every owner's snapshot for ``aggregation`` stands (they agree by schedule)."""
    from jaxmg.federation.owner import OwnerRun
    from jaxmg.federation.owner import snapshot_path as owner_snapshot

    name = trainer.env.microgrid_names[0]
    return OwnerRun.iteration_of(owner_snapshot(out, name, aggregation))


def latest_snapshot(out: Path, trainer: Trainer) -> int | None:
    """The newest aggregation for which every owner and the grid saved their state."""
    from jaxmg.federation.grid import snapshot_path as grid_snapshot
    from jaxmg.federation.owner import snapshot_path as owner_snapshot

    names = trainer.env.microgrid_names
    folder = out / "owners" / names[0]
    found = sorted((int(p.stem.split("_")[1]) for p in folder.glob("aggregation_*.msgpack")), reverse=True)
    for aggregation in found:
        if (
            all(owner_snapshot(out, n, aggregation).is_file() for n in names)
            and grid_snapshot(out, resume_point(out, trainer, aggregation)).is_file()
        ):
            return aggregation
    return None


def _last_line(group: ProcessGroup, name: str) -> str:
    lines = [line.strip() for line in group.log_tail(name, 40).splitlines() if line.strip()]
    return lines[-1] if lines else "no output"


def _progress(log: Path) -> int:
    from jaxmg.federation.grid import PROGRESS

    if not log.exists():
        return 0
    lines = [line for line in log.read_text(errors="replace").splitlines() if line.startswith(PROGRESS)]
    return int(lines[-1].split()[1]) if lines else 0


def assemble_checkpoint(out: Path, trainer: Trainer, params, record: dict, seed: int) -> None:
    """A train.fedsac checkpoint of the owners' actors, critics and statistics (for evaluation and replay)."""
    from jaxmg.federation import snapshots

    template = trainer.init(jax.random.key(seed), params)
    pieces = []
    for owner, name in enumerate(trainer.env.microgrid_names):  # each owner's row of the template is its shape
        stats = template.stats
        target = {
            "agent": jax.tree_util.tree_map(lambda x, k=owner: x[k], template.agents),
            "stats": RunningStats(count=stats.count, mean=stats.mean[owner], m2=stats.m2[owner]),
        }
        pieces.append(snapshots.read(out / "owners" / f"{name}.msgpack", target))
    agents = jax.tree_util.tree_map(lambda *rows: jnp.stack(rows), *[p["agent"] for p in pieces])
    stats = RunningStats(
        count=pieces[0]["stats"].count,
        mean=jnp.stack([p["stats"].mean for p in pieces]),
        m2=jnp.stack([p["stats"].m2 for p in pieces]),
    )
    state = template.replace(
        agents=agents,
        stats=stats,
        iteration=jnp.int32(trainer.config.iterations),
        updates=jnp.int32(trainer.config.learning_updates),
    )
    checkpoints = ckpt.manager(out)
    try:
        ckpt.save(checkpoints, state, {**record, "iteration": trainer.config.iterations})
    finally:
        checkpoints.close()


if __name__ == "__main__":
    sys.exit(main())
