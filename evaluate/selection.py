"""Validation: how a controller does on the case's training distribution (or the suite's families), never a test draw.

    python -m evaluate.selection --policy ckpt/ [--policy ...] [--baselines baselines.json] [--cases 100]
                                 [--draws training|suite] [--out DIR]

The evaluation suite (``evaluate.benchmark``) judges controllers on the held-out test families; choosing a
hyper-parameter, a reward variant or a training length by those figures would tune to the test draws. This
module is where such choices are made instead. It draws every ``[training_families.<name>]`` of the case
(``jaxmg.env.training``) again, from a validation seed of its own (the family's training seed plus
``evaluate.draws.VALIDATION_SEED_OFFSET``; a validation seed equal to a test seed is refused), gives every
episode faults drawn from ``[training_faults]`` (per episode and agent, as in training, from a fixed key),
and, where the case has ``[training_events]``, draws benign episodes (an event, no attack) from its ranges on
its validation seed.

With ``--draws suite`` the draws are the evaluation suite's own families instead (:func:`suite_parts`): each
test family's attacks and faults and each benign family's events, from validation seeds (the family's test
seed plus the same offset), never its test draws. The training families are built harder than the suite, so
that training meets every fault with margin; a choice that must hold on the suite's mix of clean and faulty
families is made on these.

Per family and controller it reports the recovery rate (the suite's rule, :func:`jaxmg.runs.evaluation.recovered`),
on the benign episodes the unnecessary-action rate (:func:`jaxmg.runs.suite.benign_metrics`), and one
validation score per controller: the mean over the families of the recovery rate and, for the benign part,
of one minus the unnecessary-action rate. Writes ``validation.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import functools
import sys
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from tqdm import tqdm

from evaluate.benchmark import add_controller_arguments, check_controller_arguments, load_controllers
from evaluate.draws import BENIGN, suite_seeds, validation_seeds
from jaxmg import cli, outputs
from jaxmg.env.attacks import AttackScenario
from jaxmg.env.environment import EnvParams, Faults, MicrogridEnv, faults_in_axes
from jaxmg.env.events import BenignEvent, load_benign_families, never_attacked
from jaxmg.env.rollout import Trajectory, run_episode
from jaxmg.env.training import load_training_distribution
from jaxmg.grid.case import Case
from jaxmg.runs import checkpoint as ckpt
from jaxmg.runs.evaluation import recovered
from jaxmg.runs.suite import benign_metrics, out_of_vset_reach

DRAWS = ("training", "suite")  # where the validation draws come from (validation_parts)
DEFAULT_CASES = 100


@struct.dataclass
class ValidationPart:
    """One family's validation draws: attacks (or none, for a benign part), events, per-episode faults and
    the episodes' keys (each field with a leading axis of cases)."""

    name: str = struct.field(pytree_node=False)
    scenarios: AttackScenario
    events: BenignEvent
    faults: Faults
    keys: jax.Array
    benign: bool = struct.field(pytree_node=False, default=False)  # judged by its unnecessary actions
    # the family's recovery criterion (jaxmg.env.attacks.CRITERIA) and, for one that judges the frequency, the
    # case's base frequency, Hz
    criterion: str = struct.field(pytree_node=False, default="voltage")
    base_hz: float | None = struct.field(pytree_node=False, default=None)


def validation_parts(
    case: Case, env: MicrogridEnv, cases: int = DEFAULT_CASES, draws: str = "training"
) -> list[ValidationPart]:
    """The validation draws of ``draws`` (one of :data:`DRAWS`): every training family's, then the benign part
    where the case has ``[training_events]`` (``"training"``); or the evaluation suite's families
    (``"suite"``, :func:`suite_parts`)."""
    if draws not in DRAWS:
        raise ValueError(f"draws must be one of {DRAWS}, got {draws!r}")
    if draws == "suite":
        return suite_parts(case, env, cases)
    training = load_training_distribution(case, env.config)
    seeds = validation_seeds(case, env, training)
    parts = [(family.name, family.attacks.sample(cases, seeds[family.name])) for family in training.families]
    if training.events is not None:
        parts.append((BENIGN, never_attacked(cases, len(case.gfms))))
    drawn = []
    for name, scenarios in parts:
        key = jax.random.key(seeds[name])
        fault_keys = jax.random.split(key, cases)
        benign = name == BENIGN
        drawn.append(
            ValidationPart(
                name=name,
                scenarios=scenarios,
                events=training.events.events.sample(cases, seeds[name]) if benign else BenignEvent.none(cases),
                faults=jax.vmap(lambda k: training.faults.sample(k, env.n_agents))(fault_keys),
                keys=jax.random.split(jax.random.fold_in(key, 1), cases),
                benign=benign,
            )
        )
    return drawn


def suite_parts(case: Case, env: MicrogridEnv, cases: int = DEFAULT_CASES) -> list[ValidationPart]:
    """The evaluation suite's families drawn again from validation seeds (:func:`suite_seeds`): each test
    family's attacks and faults, each benign family's events, never their test draws. The training families
    are deliberately harder than the suite (every faulty training link is late, by up to two intervals), so a
    choice that must hold on the suite's mix of clean and faulty families is made here. Each family is judged
    by its own criterion; one beyond every Vset controller's reach (:func:`jaxmg.runs.suite.out_of_vset_reach`)
    is left out."""
    seeds = suite_seeds(case, env)
    drawn = []
    for family in env.config.test_families:
        if out_of_vset_reach(family):
            continue
        seed = seeds[family.name]
        faults = Faults.none(env.n_agents).with_values(env.n_agents, jnp.float32, **dict(family.faults))
        drawn.append(
            ValidationPart(
                name=family.name,
                scenarios=family.attacks.sample(cases, seed),
                events=BenignEvent.none(cases),
                faults=_every_episode(faults, cases),
                keys=jax.random.split(jax.random.key(seed), cases),
                criterion=family.criterion,
                base_hz=case.base.frequency_hz,
            )
        )
    for benign in load_benign_families(case):
        seed = seeds[benign.name]
        drawn.append(
            ValidationPart(
                name=benign.name,
                scenarios=never_attacked(cases, len(case.gfms)),
                events=benign.events.sample(cases, seed),
                faults=_every_episode(Faults.none(env.n_agents), cases),
                keys=jax.random.split(jax.random.key(seed), cases),
                benign=True,
            )
        )
    return drawn


def _every_episode(faults: Faults, cases: int) -> Faults:
    """``faults`` (each leaf per agent) on each of ``cases`` episodes: a leading axis of ``cases``."""
    return jax.tree_util.tree_map(lambda leaf: jnp.broadcast_to(leaf, (cases, *leaf.shape)), faults)


def part_rollouts(env: MicrogridEnv, params: EnvParams, part: ValidationPart, policy, carry) -> Trajectory:
    """One episode per draw of ``part``, each with its own faults (``vmap``; ``jit`` it at the call)."""
    axes = faults_in_axes(params)

    def one(batched: EnvParams, scenario, event, key):
        return run_episode(env, batched, scenario, policy, carry, key=key, event=event)

    return jax.vmap(one, in_axes=(axes, 0, 0, 0))(
        params.replace(faults=part.faults), part.scenarios, part.events, part.keys
    )


def part_figures(env: MicrogridEnv, params: EnvParams, part: ValidationPart, trajectory: Trajectory) -> dict:
    """The benign part's :func:`jaxmg.runs.suite.benign_metrics`, else the recovery rate and mean global reward."""
    if part.benign:
        return benign_metrics(params, trajectory)
    total = np.asarray(trajectory.reward).sum(axis=(1, 2))
    rate = recovered(env, params, trajectory, part.scenarios, part.criterion, part.base_hz).mean()
    return {"recovery_rate": float(rate), "mean_reward": float(np.nan_to_num(total, nan=-np.inf).mean())}


def validation_table(
    case: Case, controllers: dict, cases: int = DEFAULT_CASES, draws: str = "training"
) -> dict[str, dict[str, dict]]:
    """``{family: {controller: figures}}`` on the validation draws of ``draws`` (:func:`validation_parts`);
    ``controllers`` maps a name to ``(env, params, (policy, carry))``."""
    env = next(iter(controllers.values()))[0]
    table: dict[str, dict[str, dict]] = {}
    parts = validation_parts(case, env, cases, draws)
    with tqdm(total=len(parts) * len(controllers), desc="validation", unit="rollout set", leave=False) as bar:
        for part in parts:
            table[part.name] = {}
            for name, (controller_env, params, (policy, carry)) in controllers.items():
                bar.set_postfix_str(f"{part.name} / {name}")
                run = jax.jit(functools.partial(part_rollouts, controller_env, policy=policy, carry=carry))
                table[part.name][name] = part_figures(controller_env, params, part, run(params, part))
                bar.update()
    return table


def validation_scores(table: dict[str, dict[str, dict]]) -> dict[str, float]:
    """Per controller: the mean over the families of the recovery rate (benign: 1 - unnecessary-action rate)."""
    scores: dict[str, list[float]] = {}
    for rows in table.values():
        for name, row in rows.items():
            value = 1.0 - row["unnecessary_action_rate"] if "unnecessary_action_rate" in row else row["recovery_rate"]
            scores.setdefault(name, []).append(value)
    return {name: float(np.mean(values)) for name, values in scores.items()}


def table_markdown(table: dict[str, dict[str, dict]], names: Sequence[str], scores: dict[str, float] | None) -> str:
    """A ``{family: {controller: figures}}`` table as Markdown, a column per controller of ``names``: recovery
    per attack family, the share of events acted on needlessly per benign one, and a row of ``scores`` (the
    validation score) unless None."""
    lines = ["| family | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for family, rows in table.items():
        key = "unnecessary_action_rate" if "unnecessary_action_rate" in rows[names[0]] else "recovery_rate"
        lines.append(f"| {family} ({key.split('_')[0]}) | " + " | ".join(f"{rows[n][key]:.1%}" for n in names) + " |")
    if scores is not None:
        lines.append("| **validation score** | " + " | ".join(f"{scores[n]:.3f}" for n in names) + " |")
    return "\n".join(lines)


def add_draws_argument(parser: argparse.ArgumentParser) -> None:
    """``--draws``: which families the validation draws come from (:func:`validation_parts`)."""
    parser.add_argument(
        "--draws",
        choices=DRAWS,
        default="training",
        help="training: the case's training families with their faults (default); suite: the evaluation suite's "
        "families, their faults and benign events, drawn from validation seeds",
    )


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    add_controller_arguments(parser)
    parser.add_argument("--cases", type=cli.positive_int, default=DEFAULT_CASES, help="draws per family (100)")
    add_draws_argument(parser)
    parser.add_argument("--out", type=Path, default=Path("validation"), help="report folder (default validation/)")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The flags, checked without writing anything."""
    args = build_parser().parse_args(argv)
    check_controller_arguments(args)
    cli.check_output_folder(args.out, "--out")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: validate(parse_args(argv)))


def validate(args: argparse.Namespace) -> int:
    out = cli.output_folder(args.out, "--out")
    case, _, _, controllers = load_controllers(args)
    table = validation_table(case, controllers, args.cases, args.draws)
    scores = validation_scores(table)
    print(table_markdown(table, list(controllers), scores))
    report = {
        "case": case.name,
        "cases": args.cases,
        "draws": args.draws,
        "table": table,
        "score": scores,
        "git_revision": ckpt.git_revision(),
    }
    outputs.write_json(out / "validation.json", report)
    print(f"wrote {out / 'validation.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
