"""A lying neighbour against the consensus rule of the owners' base: what one owner's false shared correction does
to the honest owners, with plain and with clipped listening.

    python tools/lying_neighbour.py [--families persistent_10_15,persistent_5_10] [--error-gain 0.8]
                                    [--coupling 0.3] [--lies 0.5,1] [--clips inf,0.1,0.222,0.5] [--case CASE]

The owners run the consensus rule (:func:`jaxmg.env.controllers.consensus_controller`, always behind the case's
alarm) at ``--error-gain`` and ``--coupling``: the consensus base without its learned increments. Each owner in
turn reports a constant correction, each of ``+-lies`` (in action units, of [-1, 1]), to its neighbours in place of
its own, and applies the correction an honest owner would. A receiver listens to each neighbour through a clip: it hears
``u_i + clip(u_j - u_i, -c, c)`` for each clip ``c`` of ``--clips`` (``inf``: plain listening), honest neighbours
included. For each suite family (its test cases, faults and seed) and clip, it prints the honest owners' recovery
(their buses only, the paper's rule) with every owner truthful and under the worst of the lies tried, per liar and
whoever lies, and the largest deviation of an honest bus at the episode's end. The lies are constant, not searched
by gradient: a lower bound on what a liar can do.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from collections.abc import Sequence

import numpy as np

from jaxmg import cli
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--families",
        type=cli.name_list(None, "family"),
        default=("persistent_10_15", "persistent_5_10"),
        help="suite test families, comma-separated (default persistent_10_15,persistent_5_10)",
    )
    parser.add_argument("--error-gain", type=cli.positive_float, default=0.8, help="the rule's K (default 0.8)")
    parser.add_argument("--coupling", type=cli.positive_float, default=0.3, help="the rule's C (default 0.3)")
    parser.add_argument(
        "--lies", type=cli.number_list(positive=True), default=(0.5, 1.0), help="lie sizes, each with both signs"
    )
    parser.add_argument(
        "--clips",
        type=cli.number_list(positive=True, infinite=True),
        default=(float("inf"), 0.1, 0.222, 0.5),
        help="listening clips in action units, inf for plain listening (default inf,0.1,0.222,0.5)",
    )
    parser.add_argument("--case", default=DEFAULT_ISLANDED_CASE, help=f"the case (default {DEFAULT_ISLANDED_CASE})")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    args = build_parser().parse_args(argv)
    if any(lie > 1 for lie in args.lies):
        raise cli.UsageError(f"--lies {','.join(map(str, args.lies))}: a correction lies in [-1, 1]")
    return args


def listening(policy, n_agents: int, liar: int | None, lie: float, clip: float):
    """``policy`` (the consensus rule's) with owner ``liar`` reporting ``lie`` and every receiver clipping what it
    hears from each neighbour at ``clip``; the liar's own correction is the one an honest owner would apply, with
    the same listening."""
    import jax.numpy as jnp

    def step(obs, carry):
        correction, latch, filtered = carry
        reported = correction if liar is None else correction.at[liar].set(lie)
        rows, after = [], carry
        for receiver in range(n_agents):
            told = correction if receiver == liar else reported  # the liar hears the truth and acts on it
            heard = correction[receiver] + jnp.clip(told - correction[receiver], -clip, clip)
            update, after = policy(obs, (heard, latch, filtered))  # the receiver's own entry is its own correction
            rows.append(update[receiver])
        new = jnp.stack(rows)
        return new, (new, *after[1:])  # the alarm reads the observation alone: any receiver's is every owner's

    return step


def measure(args: argparse.Namespace) -> int:
    import jax.numpy as jnp
    from tqdm import tqdm

    from jaxmg.env.controllers import consensus_controller, microgrid_adjacency
    from jaxmg.env.environment import make
    from jaxmg.grid.case import load_case
    from jaxmg.runs.evaluation import family_inputs, recovered, rollouts

    case = load_case(args.case)
    env, params = make(case, action_mode="absolute")
    families = {f.name: f for f in env.config.test_families}
    unknown = [name for name in args.families if name not in families]
    if unknown:
        raise cli.UsageError(f"--families {unknown[0]}: not a test family of {case.name} ({', '.join(families)})")
    adjacency = jnp.asarray(microgrid_adjacency(case, env), params.v_steady.dtype)
    n = env.n_agents
    lies = [sign * size for size in args.lies for sign in (-1.0, 1.0)]
    runs = [(None, 0.0), *itertools.product(range(n), lies)]
    liars = " / ".join(env.microgrid_names)
    print(f"| family | clip | truthful | worst lie, liar {liars} | whoever lies | settled |")
    print("|---|---|---|---|---|---|")
    progress = tqdm(total=len(args.families) * len(args.clips) * len(runs), desc="lying neighbour", file=sys.stderr)
    for name, clip in itertools.product(args.families, args.clips):
        family_params, scenarios = family_inputs(params, families[name])
        policy, carry = consensus_controller(
            env, family_params, adjacency, error_gain=args.error_gain, consensus_gain=args.coupling
        )
        verdicts, settled = {}, {}
        for liar, lie in runs:
            trajectory = rollouts(env, family_params, scenarios, listening(policy, n, liar, lie, clip), carry)
            honest = [agent for agent in range(n) if agent != liar]
            criterion, base_hz = families[name].criterion, case.base.frequency_hz
            verdicts[liar, lie] = recovered(env, family_params, trajectory, scenarios, criterion, base_hz, honest)
            last = np.asarray(trajectory.voltage[:, -1] / family_params.v_steady)[:, honest]  # at the episode's end
            settled[liar, lie] = float(np.abs(last - 1.0).max())
            progress.update()
        per_liar = [np.logical_and.reduce([verdicts[liar, lie] for lie in lies]) for liar in range(n)]
        print(
            f"| {name} | {clip:g} | {verdicts[None, 0.0].mean():.1%} | "
            + " / ".join(f"{v.mean():.1%}" for v in per_liar)
            + f" | {np.logical_and.reduce(per_liar).mean():.1%} | truthful {settled[None, 0.0]:.2%}, "
            f"lying up to {max(v for k, v in settled.items() if k[0] is not None):.2%} |",
            flush=True,
        )
    progress.close()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: measure(parse_args(argv)))


if __name__ == "__main__":
    sys.exit(main())
