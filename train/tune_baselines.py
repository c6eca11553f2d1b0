"""Tune the classical baselines' gains on training attacks only, never on the test draws.

    python -m train.tune_baselines [--case CASE] [--draws 64] [--seed 1] [--integral-gains G,G,...]
        [--error-gains G,...] [--consensus-gains G,...] --out DIR

The training set is the case's training pool (``params.scenarios``) plus ``--draws`` attacks drawn from the
test distribution's ranges (``[test_attacks]`` of ``environment.toml``) with the *training* seed ``--seed``,
which must differ from the test distribution's own seed (refused otherwise). Two controllers are tuned by
grid search, each grid rolled out in one ``vmap`` (:func:`jaxmg.env.controllers.batch_rollouts`):

- the local integral controller (``integral_controller``), over ``--integral-gains``;
- the distributed consensus controller (``consensus_controller``, the tie lines' communication graph), over
  ``--error-gains`` x ``--consensus-gains``.

Each point is scored with ``train.evaluate``'s recovery rule (inside +-band from 10 control steps after the
attack to the episode's end); the chosen gains maximise the recovery rate, then the mean global reward.
Writes ``baselines.json``: the chosen gains, the grids, every point's training scores and the training set.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxmg import cli
from jaxmg.env.attacks import AttackScenario
from jaxmg.env.controllers import batch_rollouts, consensus_controller, integral_controller, microgrid_adjacency
from jaxmg.env.environment import EnvParams, MicrogridEnv, load_env_config, make
from jaxmg.errors import UsageError
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, load_case
from train import checkpoint as ckpt
from train.evaluate import RECOVERY_STEPS, recovered

DEFAULT_TRAINING_SEED = 1
DEFAULT_INTEGRAL_GAINS = (0.1, 0.2, 0.4, 0.6, 0.8, 1.0, 1.2, 1.5)
DEFAULT_ERROR_GAINS = (0.4, 0.6, 0.8, 1.0, 1.2, 1.5)
DEFAULT_CONSENSUS_GAINS = (0.0, 0.02, 0.05, 0.1, 0.2)


def gain_list(text: str) -> tuple[float, ...]:
    """An argparse type: comma-separated finite, non-negative gains, at least one, e.g. ``0.4,0.8``."""
    parts = text.split(",")
    try:
        gains = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be comma-separated numbers, got {text!r}") from None
    if not all(math.isfinite(g) and g >= 0 for g in gains):
        raise argparse.ArgumentTypeError(f"gains must be finite and non-negative, got {text!r}")
    return gains


def training_attacks(env: MicrogridEnv, params: EnvParams, draws: int, seed: int) -> AttackScenario:
    """The training pool plus ``draws`` attacks from the test ranges drawn with the training ``seed`` (which
    must not be the test distribution's seed: raises :class:`UsageError`)."""
    test = env.config.test_attacks
    if seed == test.seed:
        raise UsageError(f"--seed {seed}: is the test distribution's seed; tuning must use a training seed")
    drawn = test.sample(draws, seed=seed)
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b.astype(a.dtype)]), params.scenarios, drawn)


def score_grid(env, params, make_policy, gains: np.ndarray, scenarios: AttackScenario) -> list[dict]:
    """Per row of ``gains`` (G, k): recovery rate (``train.evaluate``'s rule) and mean global reward."""
    trajectory = batch_rollouts(env, params, make_policy, jnp.asarray(gains), scenarios)
    rows = []
    for g in range(gains.shape[0]):
        one = jax.tree_util.tree_map(lambda x, g=g: x[g], trajectory)
        total = np.asarray(one.reward).sum(axis=(1, 2))  # (cases,)
        rows.append(
            {
                "recovery_rate": float(recovered(env, params, one, scenarios).mean()),
                "mean_reward": float(np.nan_to_num(total, nan=-np.inf).mean()),
            }
        )
    return rows


def best(rows: list[dict]) -> int:
    """The row with the highest recovery rate, then the highest mean reward (the first one on a tie)."""
    return max(range(len(rows)), key=lambda k: (rows[k]["recovery_rate"], rows[k]["mean_reward"], -k))


def tune(env, params, adjacency, scenarios, integral_gains, error_gains, consensus_gains) -> dict:
    """Grid search of both baselines on ``scenarios``; returns the chosen gains and every point's scores."""
    integral = np.array([[g] for g in integral_gains])
    integral_rows = score_grid(
        env, params, lambda row: integral_controller(env, params, gain=row[0]), integral, scenarios
    )
    pairs = np.array([[e, c] for e in error_gains for c in consensus_gains])
    consensus_rows = score_grid(
        env,
        params,
        lambda row: consensus_controller(env, params, adjacency, error_gain=row[0], consensus_gain=row[1]),
        pairs,
        scenarios,
    )
    i, c = best(integral_rows), best(consensus_rows)
    return {
        "integral": {
            "gain": float(integral[i, 0]),
            "training_score": integral_rows[i],
            "grid": [{"gain": float(g[0]), **r} for g, r in zip(integral, integral_rows, strict=True)],
        },
        "consensus": {
            "error_gain": float(pairs[c, 0]),
            "consensus_gain": float(pairs[c, 1]),
            "training_score": consensus_rows[c],
            "grid": [
                {"error_gain": float(p[0]), "consensus_gain": float(p[1]), **r}
                for p, r in zip(pairs, consensus_rows, strict=True)
            ],
        },
    }


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    parser.add_argument("--case", default=DEFAULT_ISLANDED_CASE, help="a case name or a case folder")
    parser.add_argument("--draws", type=cli.positive_int, default=64, help="attacks drawn beside the pool")
    parser.add_argument(
        "--seed",
        type=cli.non_negative_int,
        default=DEFAULT_TRAINING_SEED,
        help=f"training seed of the draws (default {DEFAULT_TRAINING_SEED}; never the test seed)",
    )
    parser.add_argument("--integral-gains", type=gain_list, default=DEFAULT_INTEGRAL_GAINS)
    parser.add_argument("--error-gains", type=gain_list, default=DEFAULT_ERROR_GAINS)
    parser.add_argument("--consensus-gains", type=gain_list, default=DEFAULT_CONSENSUS_GAINS)
    parser.add_argument("--out", type=Path, required=True, help="folder for baselines.json")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The flags, checked without writing anything."""
    args = build_parser().parse_args(argv)
    cli.check_output_folder(args.out, "--out")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: run(parse_args(argv)))


def run(args: argparse.Namespace) -> int:
    case = load_case(args.case)
    config, _ = load_env_config(case)
    if args.seed == config.test_attacks.seed:  # refused before anything is built or written
        raise UsageError(f"--seed {args.seed}: is the test distribution's seed; tuning must use a training seed")
    env, params = make(case)
    adjacency = microgrid_adjacency(case, env)
    scenarios = training_attacks(env, params, args.draws, args.seed)
    out = cli.output_folder(args.out, "--out")
    started = time.perf_counter()
    result = tune(env, params, adjacency, scenarios, args.integral_gains, args.error_gains, args.consensus_gains)
    seconds = time.perf_counter() - started
    report = {
        "case": case.name,
        "training_set": {
            "pool": len(params.scenarios),
            "draws": args.draws,
            "seed": args.seed,
            "test_seed_avoided": config.test_attacks.seed,
        },
        "recovery_rule": f"inside +-{float(params.band):.0%} from {RECOVERY_STEPS} control steps after the attack "
        "to the episode end",
        "selection": "highest training recovery rate, then highest mean global reward",
        "adjacency": {"agents": list(env.microgrid_names), "matrix": adjacency.astype(int).tolist()},
        **result,
        "tuning_seconds": round(seconds, 1),
        "git_revision": ckpt.git_revision(),
    }
    ckpt.write_json(out / "baselines.json", report)
    i, c = result["integral"], result["consensus"]
    print(
        f"{len(scenarios)} training attacks: integral gain {i['gain']:g} "
        f"(recovery {i['training_score']['recovery_rate']:.1%}, mean reward {i['training_score']['mean_reward']:.3f}); "
        f"consensus error gain {c['error_gain']:g}, consensus gain {c['consensus_gain']:g} "
        f"(recovery {c['training_score']['recovery_rate']:.1%}, mean reward {c['training_score']['mean_reward']:.3f}) "
        f"in {seconds:.0f} s"
    )
    print(f"wrote {out / 'baselines.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
