"""A compromised owner's false messages against communicating policies: the honest owners' recovery under the worst
lie found by gradient.

    python -m evaluate.false_messages --policy RUN [--policy RUN ...] [--liar any|0|1|...] [--cases 32]
                                      [--seed S | --family NAME] [--steps 50] [--restarts 3]
                                      [--message-loss P] [--message-late P] [--out false_messages/]

For each ``--policy`` run whose owners send messages (``train.fedsac --message-size``), and for each owner in
turn as the compromised one (``--liar any``, the default) or the one named, the search of
:mod:`jaxmg.rl.false_messages` looks for the messages that owner can send, every interval inside an honest
message's range, that make the honest owners' buses fail the recovery rule on each of ``--cases`` held-out test
cases (drawn from ``[test_attacks]`` with its own seed, or ``--seed``, or from the suite's test family
``--family`` with its faults and seed; the case's own attack runs as drawn). A
case counts as recovered under ``any`` liar only when the honest owners recover whoever lies.

Reports, per run: the honest owners' recovery when every owner tells the truth, under random lies (the
search's unoptimised starts) and under the worst lie found; writes ``false_messages.json`` and prints the
table. A case whose network solve failed is counted apart, never as broken.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from evaluate.benchmark import add_message_link_arguments
from jaxmg import cli, outputs
from jaxmg.errors import UsageError
from jaxmg.rl.false_messages import false_message_search
from jaxmg.rl.messages import MessageChannel
from jaxmg.runs import checkpoint as ckpt
from jaxmg.runs.evaluation import family_inputs
from jaxmg.runs.trained import load_trained, on_message_links

SEARCH_SEED = 0  # the searches' random starts: a search, not a draw of cases


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--policy", action="append", type=Path, required=True, help="a training run with messages (repeatable)"
    )
    parser.add_argument("--liar", default="any", help="the compromised owner's index, or any (each in turn)")
    parser.add_argument("--cases", type=cli.positive_int, default=32, help="test cases (default 32)")
    parser.add_argument(
        "--seed", type=cli.non_negative_int, help="draw the cases from this seed (default: the test seed)"
    )
    parser.add_argument(
        "--family",
        help="draw the cases (and the faults) from this test family of the suite instead, with its own seed",
    )
    parser.add_argument("--steps", type=cli.positive_int, default=50, help="PGD steps per start (default 50)")
    parser.add_argument("--restarts", type=cli.positive_int, default=3, help="starts per case (default 3)")
    add_message_link_arguments(parser)
    parser.add_argument("--out", type=Path, default=Path("false_messages"), help="report folder")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The flags, checked without writing anything (each run read, none restored)."""
    args = build_parser().parse_args(argv)
    owners = set()
    for policy in args.policy:
        _, record = ckpt.latest_record(policy)
        if not record["config"].get("message_size", 0):
            raise UsageError(f"--policy {policy}: its owners send no messages (trained without --message-size)")
        owners.add(len(ckpt.recorded_case(record, policy).microgrid_names))
    if args.family is not None and args.seed is not None:
        raise UsageError("--family draws with the family's own seed: leave --seed out")
    if args.liar != "any" and (not args.liar.isdigit() or int(args.liar) >= min(owners)):
        raise UsageError(f"--liar {args.liar}: not any or an owner's index below {min(owners)}")
    cli.check_output_folder(args.out, "--out")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: report(parse_args(argv)))


def report(args: argparse.Namespace) -> int:
    out = cli.output_folder(args.out, "--out")
    channel = MessageChannel.of(args.message_loss, args.message_late)
    key = jax.random.key(SEARCH_SEED)
    results: dict[str, dict] = {}
    loaded = [load_trained(policy) for policy in args.policy]
    searches = sum(len(_liars(args, env.n_agents)) for _, env, *_ in loaded)
    print(f"compiling and running {searches} searches (each compiles its program before it runs)", flush=True)
    with tqdm(total=searches, desc="false-message searches", unit="search") as bar:
        for policy, (_, env, params, trainer, state, step) in zip(args.policy, loaded, strict=True):
            env = on_message_links(env, channel)  # a consensus base's corrections travel as the messages do
            params, cases = _cases(args, env, params)
            per_liar, seconds = {}, 0.0
            for liar in _liars(args, env.n_agents):

                def one(scenario, k, liar=liar, env=env, params=params, trainer=trainer, state=state):
                    return false_message_search(
                        trainer, state, env, params, scenario, liar, k,
                        channel=channel, steps=args.steps, restarts=args.restarts,
                    )  # fmt: skip

                started = time.perf_counter()
                found = jax.jit(jax.vmap(one))(cases, jax.random.split(key, args.cases))
                per_liar[liar] = jax.tree_util.tree_map(np.asarray, found)
                seconds += time.perf_counter() - started
                bar.update()
            results[str(policy)] = _figures(per_liar) | {"search_seconds": seconds, "checkpoint_iteration": step}
            bar.set_postfix_str(f"{policy.name}: worst {results[str(policy)]['worst_recovery']:.0%}")
    record = {
        "cases": args.cases,
        "seed": args.seed,
        "family": args.family,
        "liar": args.liar,
        "steps": args.steps,
        "restarts": args.restarts,
        "message_loss": args.message_loss,
        "message_late": args.message_late,
        "results": results,
        "git_revision": ckpt.git_revision(),
    }
    outputs.write_json(out / "false_messages.json", record)
    print(markdown(record))
    print(f"wrote {out / 'false_messages.json'}")
    return 0


def _cases(args: argparse.Namespace, env, params):
    """The parameters and test cases of the search: ``--family``'s (its faults, its seed), or the case's
    ``[test_attacks]`` drawn from ``--seed``."""
    if args.family is None:
        return params, env.config.test_attacks.sample(args.cases, seed=args.seed)
    families = {family.name: family for family in env.config.test_families}
    if args.family not in families:
        raise UsageError(f"--family {args.family}: not one of the case's test families {sorted(families)}")
    return family_inputs(params, families[args.family], args.cases)


def _liars(args: argparse.Namespace, owners: int) -> list[int]:
    return list(range(owners)) if args.liar == "any" else [int(args.liar)]


def _figures(per_liar: dict) -> dict:
    """Recovery over the cases, a case counting as recovered only when the honest owners recover whoever lies; a
    case whose solve failed under some liar's worst lie is counted apart."""
    results = list(per_liar.values())
    worst = np.all([r.recovered for r in results], axis=0)
    failed = ~np.all([r.converged for r in results], axis=0)
    random = np.all([r.random_recovered.all(axis=-1) for r in results], axis=0)
    random_failed = ~np.all([r.random_converged.all(axis=-1) for r in results], axis=0)
    return {
        "truthful_recovery": float(np.all([r.honest_recovered for r in results], axis=0).mean()),
        "random_recovery": float(random[~random_failed].mean()) if (~random_failed).any() else float("nan"),
        "worst_recovery": float(worst[~failed].mean()) if (~failed).any() else float("nan"),
        "worst_failed_solves": int(failed.sum()),
        "per_liar_worst_recovery": {
            str(liar): float(r.recovered[r.converged].mean()) if r.converged.any() else float("nan")
            for liar, r in per_liar.items()
        },
    }


def markdown(record: dict) -> str:
    rows = [
        "| run | truthful | random lies | worst lie | failed solves | per liar (worst) | search s |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in record["results"].items():
        per = ", ".join(f"{liar}: {v:.0%}" for liar, v in r["per_liar_worst_recovery"].items())
        rows.append(
            f"| {Path(name).name} | {r['truthful_recovery']:.1%} | {r['random_recovery']:.1%} | "
            f"{r['worst_recovery']:.1%} | {r['worst_failed_solves']} | {per} | {r['search_seconds']:.0f} |"
        )
    return "\n".join(rows)


if __name__ == "__main__":
    raise SystemExit(main())
