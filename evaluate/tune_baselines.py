"""Tune the classical baselines' gains on validation draws only, never on the test draws.

    python -m evaluate.tune_baselines [--case CASE] [--cases 100] [--integral-gains G,G,...]
        [--error-gains G,...] [--consensus-gains G,...] [--arming-levels L,...] [--draws training|suite] --out DIR

The tuning set is the validation set of ``evaluate.selection``: every ``[training_families.<name>]`` of the
case drawn on its validation seed, each episode with faults from ``[training_faults]`` (meter noise, bias,
stale readings, late and dropped corrections), and the benign episodes of ``[training_events]``; ``--cases``
draws per family. A gain that the test families' faults would punish is punished here by the same kinds
of faults, drawn from the training ranges. With ``--draws suite`` the tuning set is the evaluation suite's
families drawn from validation seeds instead (:func:`evaluate.selection.suite_parts`). Two controllers are
tuned by grid search, each grid rolled out in one ``vmap`` per family:

- the local integral controller (``integral_controller``), over ``--integral-gains``;
- the distributed consensus controller (``consensus_controller``, the tie lines' communication graph), over
  ``--error-gains`` x ``--consensus-gains``.

Each point is scored with the validation score (:func:`evaluate.selection.validation_scores`: the mean over
the families of the recovery rate, ``evaluate.policy``'s rule, and of one minus the unnecessary-action rate on
the benign episodes); the chosen gains maximise it, then the mean global reward over the attack families.
Each grid is searched at every level of the owners' voltage alarm in ``--arming-levels`` (:mod:`jaxmg.env.arming`;
0 is always armed): the alarm is one more setting of each controller, chosen with its gains.
Writes ``baselines.json``: the chosen gains, the grids, every point's scores and the tuning set.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from evaluate.draws import VALIDATION_SEED_OFFSET
from evaluate.selection import (
    DEFAULT_CASES,
    add_draws_argument,
    part_figures,
    part_rollouts,
    validation_parts,
    validation_scores,
)
from jaxmg import cli, outputs
from jaxmg.env.controllers import consensus_controller, integral_controller, microgrid_adjacency
from jaxmg.env.environment import load_env_config, make
from jaxmg.env.recovery import RECOVERY_STEPS
from jaxmg.errors import UsageError
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, load_case
from jaxmg.runs import checkpoint as ckpt

DEFAULT_INTEGRAL_GAINS = (0.1, 0.2, 0.4, 0.6, 0.8, 1.0, 1.2, 1.5)
DEFAULT_ERROR_GAINS = (0.4, 0.6, 0.8, 1.0, 1.2, 1.5)
DEFAULT_CONSENSUS_GAINS = (0.0, 0.02, 0.05, 0.1, 0.2)
DEFAULT_ARMING_LEVELS = (0.0, 0.006, 0.008)  # pu: off, and two levels inside the benign events' range


GAINS = cli.number_list()  # the argparse type of a gain list, e.g. 0.4,0.8


def score_grid(env, params, make_policy, gains: np.ndarray, parts) -> list[dict]:
    """Per row of ``gains`` (G, k): the validation score, the mean reward over the attack families and the
    figures of every part (``evaluate.selection``), each grid in one ``vmap`` per part."""
    gains_array = jnp.asarray(gains, params.v_steady.dtype)

    def grid(part):
        def one(row):
            policy, carry = make_policy(row)
            return part_rollouts(env, params, part, policy, carry)

        return jax.vmap(one)(gains_array)

    run = jax.jit(grid)
    tables = [{} for _ in range(gains.shape[0])]
    for part in parts:
        trajectory = run(part)
        for g in range(gains.shape[0]):
            one = jax.tree_util.tree_map(lambda x, g=g: x[g], trajectory)
            tables[g][part.name] = {"point": part_figures(env, params, part, one)}
    rows = []
    for table in tables:
        rewards = [rows_["point"]["mean_reward"] for rows_ in table.values() if "recovery_rate" in rows_["point"]]
        rows.append(
            {
                "validation_score": validation_scores(table)["point"],
                "mean_reward": float(np.mean(rewards)),
                "families": {name: figures["point"] for name, figures in table.items()},
            }
        )
    return rows


def best(rows: list[dict]) -> int:
    """The row with the highest validation score, then the highest mean reward (the first one on a tie)."""
    return max(range(len(rows)), key=lambda k: (rows[k]["validation_score"], rows[k]["mean_reward"], -k))


def tune(env, params, adjacency, parts, integral_gains, error_gains, consensus_gains, arming_levels) -> dict:
    """Grid search of both baselines on the validation ``parts``, at every alarm level of ``arming_levels``
    (:mod:`jaxmg.env.arming`; a level is static, so one compiled grid per level); returns the chosen settings
    and every point's scores."""
    integral = np.array([[g] for g in integral_gains])
    pairs = np.array([[e, c] for e in error_gains for c in consensus_gains])
    print(
        f"compiling and running the grids: {len(arming_levels)} alarm levels x ({len(integral)} integral gains, "
        f"{len(pairs)} consensus gain pairs) on {len(parts)} validation parts (each grid compiles its program first)",
        flush=True,
    )
    integral_points, consensus_points = [], []
    progress = _progress(2 * len(arming_levels))
    for level in arming_levels:
        armed_env = env.with_arming_level(level)
        rows = score_grid(
            armed_env, params, lambda row, e=armed_env: integral_controller(e, params, gain=row[0]), integral, parts
        )
        progress(f"integral at alarm {level:g}", rows)
        integral_points += [
            {"gain": float(g[0]), "arming_level": float(level), **r} for g, r in zip(integral, rows, strict=True)
        ]
        rows = score_grid(
            armed_env,
            params,
            lambda row, e=armed_env: consensus_controller(
                e, params, adjacency, error_gain=row[0], consensus_gain=row[1]
            ),
            pairs,
            parts,
        )
        progress(f"consensus at alarm {level:g}", rows)
        consensus_points += [
            {"error_gain": float(p[0]), "consensus_gain": float(p[1]), "arming_level": float(level), **r}
            for p, r in zip(pairs, rows, strict=True)
        ]
    return {"integral": _chosen(integral_points), "consensus": _chosen(consensus_points)}


def _progress(total: int):
    """A function that prints one flushed line per grid searched: which, its best score, its seconds."""
    done, last = 0, time.perf_counter()

    def report(grid: str, rows: list[dict]) -> None:
        nonlocal done, last
        done += 1
        now = time.perf_counter()
        score = max(row["validation_score"] for row in rows)
        print(f"[{done}/{total}] {grid}: best validation score {score:.3f} ({now - last:.0f} s)", flush=True)
        last = now

    return report


def _chosen(points: list[dict]) -> dict:
    """A baseline's best grid point (:func:`best`): its settings, its scores on the tuning set, and the grid."""
    settings = ("validation_score", "mean_reward", "families")
    winner = points[best(points)]
    return {
        **{k: v for k, v in winner.items() if k not in settings},
        "training_score": {k: winner[k] for k in settings},
        "grid": points,
    }


def _listed(values: Sequence[float]) -> str:
    return "default " + ",".join(f"{v:g}" for v in values)


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    parser.add_argument("--case", default=DEFAULT_ISLANDED_CASE, help="a case name or a case folder")
    parser.add_argument("--cases", type=cli.positive_int, default=DEFAULT_CASES, help="validation draws per family")
    add_draws_argument(parser)
    parser.add_argument(
        "--integral-gains", type=GAINS, default=DEFAULT_INTEGRAL_GAINS, help=_listed(DEFAULT_INTEGRAL_GAINS)
    )
    parser.add_argument("--error-gains", type=GAINS, default=DEFAULT_ERROR_GAINS, help=_listed(DEFAULT_ERROR_GAINS))
    parser.add_argument(
        "--consensus-gains", type=GAINS, default=DEFAULT_CONSENSUS_GAINS, help=_listed(DEFAULT_CONSENSUS_GAINS)
    )
    parser.add_argument(
        "--arming-levels",
        type=GAINS,
        default=DEFAULT_ARMING_LEVELS,
        help=f"pu: the owners' voltage alarm levels tried (0: always armed; {_listed(DEFAULT_ARMING_LEVELS)})",
    )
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
    config, _ = load_env_config(case)  # a bad environment file is reported before anything is built or written
    if max(args.arming_levels) >= config.band:
        raise UsageError(f"--arming-levels {max(args.arming_levels):g}: must be below the band, {config.band:g}")
    env, params = make(case)
    adjacency = microgrid_adjacency(case, env)
    parts = validation_parts(case, env, args.cases, args.draws)
    out = cli.output_folder(args.out, "--out")
    started = time.perf_counter()
    result = tune(
        env, params, adjacency, parts, args.integral_gains, args.error_gains, args.consensus_gains, args.arming_levels
    )
    seconds = time.perf_counter() - started
    report = {
        "case": case.name,
        "tuning_set": {
            "families": [part.name for part in parts],
            "cases_per_family": args.cases,
            "draws": args.draws,
            "seed_offset": VALIDATION_SEED_OFFSET,
            "faults": "per episode and agent from [training_faults]"
            if args.draws == "training"
            else "each test family's own",
        },
        "recovery_rule": f"inside +-{float(params.band):.0%} from {RECOVERY_STEPS} control steps after the attack "
        "to the episode end",
        "selection": "highest validation score, then highest mean global reward over the attack families",
        "adjacency": {"agents": list(env.microgrid_names), "matrix": adjacency.astype(int).tolist()},
        **result,
        "tuning_seconds": round(seconds, 1),
        "git_revision": ckpt.git_revision(),
    }
    outputs.write_json(out / "baselines.json", report)
    i, c = result["integral"], result["consensus"]
    print(
        f"{len(parts)} validation families x {args.cases}: integral gain {i['gain']:g}, alarm {i['arming_level']:g} "
        f"(score {i['training_score']['validation_score']:.3f}); consensus error gain {c['error_gain']:g}, "
        f"consensus gain {c['consensus_gain']:g}, alarm {c['arming_level']:g} "
        f"(score {c['training_score']['validation_score']:.3f}) in {seconds:.0f} s"
    )
    print(f"wrote {out / 'baselines.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
