"""Per-round latency of a critic aggregation over Flower on loopback, with and without secure aggregation.

    python -m benchmarks.federation_latency [--owners 3,5,10] [--rounds 30] [--out federation_latency.json]

Starts the run's own Flower server (``jaxmg.federation.server``: the strategy, the mean or the masked sum)
and ``--owners`` owner processes that answer every round at once with a critic and a target critic of the
three-microgrid case's size (masked, after an X25519 key agreement, for ``secagg``): a round's wall time is
then the communication and the aggregation alone, measured at the server from instructions sent to aggregate
made. The baseline is the plain mean at the same number of owners, measured in the same run; the figure is the
median round over ``--rounds`` (the first, which connects everyone, left out), and secure over plain as a ratio.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from jaxmg import cli, outputs
from jaxmg.processes import ProcessGroup, free_port


def critic_size() -> int:
    """The number of parameters of one owner's critic in the default case (the SAC twin critic)."""
    import jax
    from jax.flatten_util import ravel_pytree

    from jaxmg.env.environment import make
    from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, load_case
    from jaxmg.rl.trainer import PRESETS, TrainConfig, make_trainer

    case = load_case(DEFAULT_ISLANDED_CASE)
    preset = {k: v for k, v in PRESETS["robust"].items() if k != "total_env_steps"}
    trainer, _ = make_trainer(case, TrainConfig(**preset), base=make(case))
    return int(ravel_pytree(trainer.sac.init(jax.random.key(0)).critic)[0].size)


def answer(server: str, owner: int, size: int, aggregator: str) -> None:
    """An owner that answers every round at once (the latency client)."""
    import flwr
    from flwr.compat.client.app import start_client

    from jaxmg.federation.server import masked_vectors, pair_keys_from, public_key

    critic = np.random.default_rng(owner).normal(scale=0.05, size=(2, size)).astype(np.float32)
    private, public = public_key()

    class Answering(flwr.client.NumPyClient):
        def __init__(self) -> None:
            self.pairs: dict = {}

        def fit(self, parameters, config):
            metrics = {"owner": owner}
            if int(config["keys"]):
                return [np.frombuffer(public, np.uint8)], 1, metrics
            if aggregator != "secagg":
                return [critic[0], critic[1]], 1, metrics
            if not self.pairs:
                self.pairs = pair_keys_from(config, owner, private)
            return masked_vectors(owner, self.pairs, int(config["aggregation"]), [critic[0], critic[1]]), 1, metrics

    start_client(server_address=server, client=Answering().to_client(), insecure=True)


def measure(owners: int, aggregator: str, rounds: int, size: int, folder: Path) -> list[float]:
    """The wall time of every round but the first, in seconds."""
    port = free_port()
    server = f"127.0.0.1:{port}"
    log = folder / f"{aggregator}_{owners}.jsonl"
    me = [sys.executable, "-m", "benchmarks.federation_latency"]
    with ProcessGroup(folder / f"{aggregator}_{owners}") as group:
        serve = group.start(
            "server",
            [
                *me,
                "--serve",
                server,
                "--aggregator",
                aggregator,
                "--owners-now",
                str(owners),
                "--rounds",
                str(rounds),
                "--log",
                str(log),
            ],
        )
        for owner in range(owners):
            group.start(
                f"owner{owner}",
                [*me, "--answer", server, "--owner", str(owner), "--size", str(size), "--aggregator", aggregator],
            )
        serve.wait(timeout=600)
        if serve.returncode != 0:
            raise RuntimeError(f"the server exited with {serve.returncode}:\n{group.log_tail('server')}")
    times = [json.loads(line)["round_s"] for line in log.read_text().splitlines()]
    return times[1:]


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    parser.add_argument("--owners", type=cli.number_list(positive=True), default=(3, 5, 10))
    parser.add_argument("--rounds", type=cli.positive_int, default=30)
    parser.add_argument("--out", type=Path, default=Path("federation_latency.json"))
    for hidden in ("--serve", "--answer", "--log", "--aggregator"):
        parser.add_argument(hidden, help=argparse.SUPPRESS)
    parser.add_argument("--owner", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--owners-now", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--size", type=int, help=argparse.SUPPRESS)
    return parser


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The flags, checked without writing anything; Flower (the extra ``federated``) must be installed."""
    args = build_parser().parse_args(argv)
    cli.require_extra("benchmarks.federation_latency", "federated", ("flwr",))
    if not (args.serve or args.answer):
        cli.check_output_file(args.out, "--out")
    return args


def main(argv: list[str] | None = None) -> int:
    return cli.run(lambda: work(parse_args(argv)))


def work(args: argparse.Namespace) -> int:
    if args.serve:
        from jaxmg.federation.server import serve

        serve(args.serve, args.aggregator, args.owners_now, args.rounds, Path(args.log))
        return 0
    if args.answer:
        answer(args.answer, args.owner, args.size, args.aggregator)
        return 0
    cli.writable_output_file(args.out, "--out")
    size = critic_size()
    results = {"critic_parameters": size, "rounds": args.rounds, "owners": {}}
    with tempfile.TemporaryDirectory() as folder:
        for owners in (int(n) for n in args.owners):
            row = {}
            for aggregator in ("mean", "secagg"):
                start = time.perf_counter()
                times = measure(owners, aggregator, args.rounds, size, Path(folder))
                row[aggregator] = {
                    "median_ms": 1e3 * statistics.median(times),
                    "max_ms": 1e3 * max(times),
                    "wall_s": time.perf_counter() - start,
                }
            row["secagg_over_mean"] = row["secagg"]["median_ms"] / row["mean"]["median_ms"]
            results["owners"][owners] = row
            print(
                f"{owners} owners: mean {row['mean']['median_ms']:.1f} ms, secagg {row['secagg']['median_ms']:.1f} ms"
                f" per round (median of {args.rounds - 1}), x{row['secagg_over_mean']:.2f}",
                flush=True,
            )
    outputs.write_text(args.out, json.dumps(results, indent=1) + "\n")
    print(f"critic + target of {size} parameters each; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
