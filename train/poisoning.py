"""``python -m train.experiments poisoning``: every aggregator against every poisoning by a compromised owner.

    python -m train.experiments poisoning [--aggregators mean,median,...] [--poisonings none,sign_flip,...]
                                          [--poisoned-owner 0] [--seeds 1] [--cases N] [any train.fedsac
                                          training flag] [--out experiments/poisoning/]

Each (aggregator, poisoning) is a FedSAC training (``train.fedsac --aggregator A --poisoning P``, the other
training flags from that command's parser, as ``train.experiments seeds`` takes them) of ``--seeds`` seeds in
one vmapped program, and each seed's deterministic policy runs the evaluation suite (``evaluate.benchmark``'s
families, their own seeds). The compromised owner (``--poisoned-owner``) controls its grid as trained; only
what it sends to the aggregation is poisoned (``jaxmg.rl.poisoning``), so the suite measures what the honest
owners' training kept.

Per cell: the normalised score on the suite (0 = no control, 1 = every attack recovered; the families out of
every Vset controller's reach left out, as in the suite's own score) and the mean recovery over the same
families, medians over seeds. The ``none`` column is each aggregator's clean run; its training time over the
mean's, in the same run, is the aggregator's cost.

Writes ``poisoning.json`` (every cell's per-seed figures), ``poisoning.md`` and ``poisoning_scores.png``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from jaxmg import cli, outputs
from jaxmg.env.controllers import no_control
from jaxmg.env.environment import make
from jaxmg.errors import UsageError
from jaxmg.grid.case import load_case
from jaxmg.rl.aggregators import AGGREGATORS, check_learners
from jaxmg.rl.poisoning import POISONINGS
from jaxmg.rl.seeds import train_seeds
from jaxmg.rl.trainer import make_trainer
from jaxmg.runs import checkpoint as ckpt
from jaxmg.runs.suite import out_of_vset_reach, suite_table
from train import fedsac
from train import seeds as seeds_experiment

DEFAULT_AGGREGATORS = ("mean", "median", "trimmed", "geometric_median", "centered_clip", "clipped_secagg")
NOT_FORWARDED = seeds_experiment.NOT_FORWARDED | {"poisoning"}


def add_flags(parser: argparse.ArgumentParser) -> None:
    for action in fedsac.build_parser()._actions:
        if action.dest not in NOT_FORWARDED:
            parser._add_action(action)
    aggregators = tuple(name for name in AGGREGATORS if name != "none")
    parser.add_argument(
        "--aggregators",
        type=cli.name_list(aggregators, "aggregator"),
        default=DEFAULT_AGGREGATORS,
        help=f"comma-separated, of {', '.join(aggregators)} (default {','.join(DEFAULT_AGGREGATORS)})",
    )
    parser.add_argument(
        "--poisonings",
        type=cli.name_list(POISONINGS, "poisoning"),
        default=POISONINGS,
        help=f"comma-separated, of {', '.join(POISONINGS)}",
    )
    parser.add_argument("--seeds", type=cli.positive_int, default=1, help="seeds per cell (default 1)")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--cases", type=cli.positive_int, help="cases per family (default: each family's own)")
    parser.add_argument("--out", type=Path, default=Path("experiments/poisoning"), help="report folder")


def check_args(args: argparse.Namespace) -> None:
    """The checks of ``parse_args`` (writing nothing); ``args.configs`` gets every cell's TrainConfig."""
    fedsac.config_from_args(args)  # the training flags' own checks, before any cell's
    args.configs = {}
    for aggregator in args.aggregators:
        for poisoning in args.poisonings:
            cell = argparse.Namespace(
                **{**vars(args), "mode": "fed", "learners": None, "twin_fraction": None},
                aggregator=aggregator,
                poisoning=poisoning,
            )
            try:
                args.configs[aggregator, poisoning] = fedsac.config_from_args(cell)
            except UsageError as error:
                raise UsageError(f"--aggregators {aggregator} with --poisonings {poisoning}: {error}") from None
    cli.check_output_folder(args.out, "--out")


def run(args: argparse.Namespace) -> int:
    case = load_case(args.case)
    env, params = make(case)
    if not env.config.test_families:
        raise UsageError(f"--case {case.name}: its environment.toml has no [test_families.<name>] tables")
    for aggregator in args.aggregators:
        try:
            check_learners(aggregator, env.n_agents)
        except ValueError as error:
            raise UsageError(f"--aggregators: {error}") from None
    owner = next(iter(args.configs.values())).poisoned_owner  # every cell's
    if owner >= env.n_agents:
        raise UsageError(f"--poisoned-owner {owner}: case {case.name} has {env.n_agents} owners")
    out = cli.output_folder(args.out, "--out")
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    baseline = {
        f: rows["no control"]
        for f, rows in suite_table(env, params, case, {"no control": no_control(env)}, args.cases).items()
    }
    skip = [family.name for family in env.config.test_families if out_of_vset_reach(family)]
    report: dict = {
        "case": case.name,
        "seeds": seeds,
        "poisoned_owner": owner,
        "poisoned_microgrid": env.microgrid_names[owner],
        "no_control": baseline,
        "out_of_reach": skip,
        "cells": {},
        "git_revision": ckpt.git_revision(),
    }
    policies, trained = [], {}
    for (aggregator, poisoning), config in args.configs.items():
        trainer = make_trainer(case, config, base=(env, params))[0]
        description = f"{aggregator} vs {poisoning} x{len(seeds)}"
        with tqdm(total=config.iterations, unit="it", desc=description, disable=args.quiet) as bar:
            result = train_seeds(trainer, params, seeds, args.chunk, progress=bar.update)
        policies.append((result.state.agents, result.state.stats))
        del result.state
        trained[aggregator, poisoning] = (trainer, result)
        print(f"trained {aggregator} vs {poisoning} in {result.run_s:.0f} s", flush=True)
    # Every cell's seeds in one vmapped program per family: the actors and statistics of every cell have the same
    # shapes (an aggregator changes how critics are combined, not the policy), so the suite compiles once.
    stacked = jax.tree_util.tree_map(lambda *cells: jnp.concatenate(cells), *policies)
    first = next(iter(trained.values()))[0]
    per_policy = seeds_experiment.evaluate_seeds(
        first.deployed_env, params, case, first, stacked, len(policies) * len(seeds), args.cases
    )
    for index, ((aggregator, poisoning), (trainer, result)) in enumerate(trained.items()):
        rows = slice(index * len(seeds), (index + 1) * len(seeds))
        per_seed = {family: values[rows] for family, values in per_policy.items()}
        summary = seeds_experiment.summarize(per_seed, baseline, skip)
        recovery = [
            float(np.mean([rows_[k]["recovery_rate"] for family, rows_ in per_seed.items() if family not in skip]))
            for k in range(len(seeds))
        ]
        report["cells"][f"{aggregator}/{poisoning}"] = {
            "aggregator": aggregator,
            "poisoning": poisoning,
            "config": ckpt.config_to_json(trainer.config),
            "train_run_s": round(result.run_s, 2),
            "train_compile_s": round(result.compile_s, 2),
            "max_nonconverged_share": float(result.nonconverged.max()),
            "per_seed": per_seed,
            "normalised_score_per_seed": summary["normalised_score_per_seed"],
            "normalised_score": summary["normalised_score"]["median"],
            "recovery_per_seed": recovery,
            "recovery": float(np.median(recovery)),
        }
    outputs.write_json(out / "poisoning.json", report)
    outputs.write_text(out / "poisoning.md", markdown(report, args.aggregators, args.poisonings))
    plot_scores(report, args.aggregators, args.poisonings, out / "poisoning_scores.png")
    print(markdown(report, args.aggregators, args.poisonings))
    print(f"wrote {out / 'poisoning.json'}, {out / 'poisoning.md'}, {out / 'poisoning_scores.png'}")
    return 0


def markdown(report: dict, aggregators: tuple[str, ...], poisonings: tuple[str, ...]) -> str:
    cells = report["cells"]
    lines = [
        f"# A compromised owner ({report['poisoned_microgrid']}) against each aggregator, case {report['case']}, "
        f"{len(report['seeds'])} seed(s)",
        "",
        "Normalised score on the suite (0 = no control, 1 = every attack recovered) / mean recovery over the "
        f"families in reach (left out: {', '.join(report['out_of_reach']) or 'none'}); medians over seeds.",
        "",
        "| aggregator | " + " | ".join(poisonings) + " |",
        "|---" * (len(poisonings) + 1) + "|",
    ]
    for aggregator in aggregators:
        row = []
        for poisoning in poisonings:
            cell = cells.get(f"{aggregator}/{poisoning}")
            row.append("-" if cell is None else f"{cell['normalised_score']:.3f} / {100 * cell['recovery']:.0f} %")
        lines.append(f"| {aggregator} | " + " | ".join(row) + " |")
    clean = {a: cells.get(f"{a}/none") for a in aggregators}
    reference = clean.get("mean")
    if reference is not None:
        lines += ["", "## Clean-run cost (training time over the mean's, this run)", ""]
        for aggregator, cell in clean.items():
            if cell is not None:
                ratio = cell["train_run_s"] / reference["train_run_s"]
                lines.append(f"- {aggregator}: {cell['train_run_s']:.1f} s, x{ratio:.2f}")
    return "\n".join(lines) + "\n"


def plot_scores(report: dict, aggregators: tuple[str, ...], poisonings: tuple[str, ...], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = np.full((len(aggregators), len(poisonings)), np.nan)
    for i, aggregator in enumerate(aggregators):
        for j, poisoning in enumerate(poisonings):
            cell = report["cells"].get(f"{aggregator}/{poisoning}")
            if cell is not None and cell["normalised_score"] is not None:
                grid[i, j] = cell["normalised_score"]
    fig, ax = plt.subplots(figsize=(1.4 * len(poisonings) + 2.5, 0.55 * len(aggregators) + 1.8))
    image = ax.imshow(grid, vmin=0.0, vmax=1.0, cmap="viridis")
    for (i, j), value in np.ndenumerate(grid):
        if np.isfinite(value):
            ax.text(j, i, f"{value:.2f}", ha="center", va="center", color="w" if value < 0.6 else "k", fontsize=9)
    ax.set_xticks(range(len(poisonings)), poisonings)
    ax.set_yticks(range(len(aggregators)), aggregators)
    ax.set_xlabel(f"what the compromised owner ({report['poisoned_microgrid']}) sends")
    ax.set_ylabel("aggregator")
    ax.set_title("Normalised score on the suite (median over seeds)")
    fig.colorbar(image, ax=ax, label="normalised score [-]")
    fig.tight_layout()
    outputs.save_figure(fig, path)
    plt.close(fig)


__all__ = ["DEFAULT_AGGREGATORS", "add_flags", "check_args", "run"]
