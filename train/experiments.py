"""The paper's training experiments: FedSAC over seeds (Fig. 2a) and FedSAC against decentralized SAC (Fig. 2b).

    python -m train.experiments paper [--seeds 3] [--total-steps N] [--n-envs 256] [--out experiments/]
    python -m train.experiments seeds [--seeds 10] [--methods fed,decentralized,centralized] [...]
    python -m train.experiments poisoning [--aggregators mean,median,...] [--poisonings none,sign_flip,...] [...]

``seeds`` (``train/seeds.py``, ``python -m train.experiments seeds --help``) trains every method's seeds in
one vmapped program and reports medians over seeds on the evaluation suite; ``poisoning`` (``train/poisoning.py``)
trains every aggregator against every poisoning by a compromised owner; ``paper`` is described here.

Trains every (mode, seed) with the same configuration, logs the per-agent mean episode reward of each
chunk, then evaluates every trained policy on the held-out test attacks. Writes ``curves.csv``,
``final.csv`` (final per-agent returns and recovery of each run), ``fig2a_fedsac_seeds.png`` and
``fig2b_fed_vs_decentralized.png``.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from jaxmg import cli, outputs
from jaxmg.env.environment import make
from jaxmg.errors import UsageError
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE
from jaxmg.rl import options
from jaxmg.rl.trainer import MODES, TrainConfig, Trainer, check_finite, check_solves, nonconverged_share
from jaxmg.runs import checkpoint as ckpt
from jaxmg.runs.evaluation import rollouts, summarize
from jaxmg.runs.trained import policy_fn
from train import poisoning as poisoning_experiment
from train import seeds as seeds_experiment

COMPARED = ("fed", "decentralized")  # names of trainer.MODES


def train_run(trainer: Trainer, params, seed: int, chunk: int, run_fn, bar, names) -> tuple[object, list[dict]]:
    state = trainer.init(jax.random.key(seed), params)
    curve = []
    config = trainer.config
    while int(state.iteration) < config.iterations:
        n = min(chunk, config.iterations - int(state.iteration))
        state, metrics = run_fn(state, params, n)
        check_solves(nonconverged_share(metrics, config.n_envs), config, int(state.iteration))
        check_finite(metrics, int(state.iteration), trainer.learner_names)
        episodes = float(np.asarray(metrics.finished_episodes).sum())
        if episodes:
            returns = np.asarray(metrics.finished_return).sum(axis=0) / episodes
            curve.append(
                {
                    "iteration": int(state.iteration),
                    "env_steps": int(state.iteration) * config.n_envs,
                    **{f"return_{n}": float(r) for n, r in zip(names, returns, strict=True)},
                }
            )
        bar.update(n)
    return state, curve


def plot_curves(rows: list[dict], names: tuple[str, ...], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def stack(mode):
        seeds = sorted({r["seed"] for r in rows if r["mode"] == mode})
        runs = [[r for r in rows if r["mode"] == mode and r["seed"] == s] for s in seeds]
        length = min(len(run) for run in runs)
        steps = np.array([r["env_steps"] for r in runs[0][:length]])
        values = np.array([[[r[f"return_{n}"] for n in names] for r in run[:length]] for run in runs])
        return steps, values  # (seeds, T, agents)

    def band_plot(curves, ylabel: str, title: str, path: Path) -> None:
        """Each (label, steps, values (seeds, T)) as its mean over seeds with a ±1 std band."""
        fig, ax = plt.subplots(figsize=(7, 4))
        for label, steps, values in curves:
            mean, std = values.mean(0), values.std(0)
            ax.plot(steps, mean, label=label)
            ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
        ax.set_xlabel("env-steps")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.legend()
        ax.grid(alpha=0.3)
        fig.tight_layout()
        outputs.save_figure(fig, path)
        plt.close(fig)

    steps, fed = stack("fed")
    band_plot(
        [(f"{name}-agent", steps, fed[:, :, k]) for k, name in enumerate(names)],
        "episode reward (mean ± std over seeds)",
        "FedSAC, per agent",
        out / "fig2a_fedsac_seeds.png",
    )
    totals = []
    for mode, label in (("fed", "FedSAC"), ("decentralized", "decentralized SAC")):
        steps, values = stack(mode)
        totals.append((label, steps, values.sum(axis=2)))
    band_plot(
        totals,
        "episode reward, sum over agents",
        "FedSAC vs decentralized SAC (mean ± std over seeds)",
        out / "fig2b_fed_vs_decentralized.png",
    )


def write_csv(path: Path, rows: list[dict]) -> None:
    """``rows`` as a CSV table with a header, whole or not at all (:func:`jaxmg.outputs.atomic`)."""
    with outputs.atomic(path) as temporary, temporary.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: work(parse_args(argv)))


def work(args: argparse.Namespace) -> int:
    if args.experiment == "seeds":
        return seeds_experiment.run(args)
    return poisoning_experiment.run(args) if args.experiment == "poisoning" else paper(args)


def build_parser() -> cli.ArgumentParser:
    top = cli.ArgumentParser(description=__doc__)
    commands = top.add_subparsers(dest="experiment", required=True, metavar="{paper,seeds,poisoning}")
    parser = commands.add_parser("paper", description=__doc__, help="Figs. 2a/2b: FedSAC seeds, vs decentralized")
    seeds_experiment.add_flags(
        commands.add_parser(
            "seeds", description=seeds_experiment.__doc__, help="N seeds per method, vmapped", allow_abbrev=False
        )
    )
    poisoning_experiment.add_flags(
        commands.add_parser(
            "poisoning",
            description=poisoning_experiment.__doc__,
            help="every aggregator against every poisoning by a compromised owner",
            allow_abbrev=False,
        )
    )
    parser.add_argument("--case", default=DEFAULT_ISLANDED_CASE, help="a case name or a case folder")
    parser.add_argument("--seeds", type=cli.positive_int, default=3)
    parser.add_argument("--first-seed", type=int, default=0)
    options.add_flags(
        parser,
        TrainConfig,
        paths=("n_envs", "total_env_steps", "updates_per_iteration"),
        default_from_field=True,
    )
    parser.add_argument("--cases", type=cli.positive_int, default=600, help="test cases per trained policy")
    parser.add_argument("--chunk", type=cli.positive_int, default=50)
    parser.add_argument("--out", type=Path, default=Path("experiments"))
    return top


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The flags, checked together without writing anything."""
    args = build_parser().parse_args(argv)
    if args.experiment in ("seeds", "poisoning"):
        (seeds_experiment if args.experiment == "seeds" else poisoning_experiment).check_args(args)
        return args
    if args.total_steps < args.n_envs:
        raise UsageError(
            f"--total-steps {args.total_steps}: less than one step of the --n-envs {args.n_envs} environments"
        )
    cli.check_output_folder(args.out, "--out")
    return args


def paper(args: argparse.Namespace) -> int:
    env, params = make(args.case)
    if args.total_steps // args.n_envs < env.config.episode_steps:  # no episode would end: no curve to draw
        raise UsageError(
            f"--total-steps {args.total_steps}: with --n-envs {args.n_envs} no {env.config.episode_steps}-step "
            f"episode ends; need at least {env.config.episode_steps * args.n_envs}"
        )
    names = env.microgrid_names
    cli.output_folder(args.out, "--out")
    scenarios = env.config.test_attacks.sample(args.cases)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    curves, finals = [], []
    for mode in COMPARED:
        config = TrainConfig(
            **MODES[mode],
            n_envs=args.n_envs,
            total_env_steps=args.total_steps,
            updates_per_iteration=args.updates_per_iteration,
        )
        trainer = Trainer(env, config)
        run_fn = jax.jit(trainer.run, static_argnums=2, donate_argnums=0)
        for seed in seeds:
            start = time.perf_counter()
            with tqdm(total=config.iterations, desc=f"{mode} seed {seed}", unit="it") as bar:
                state, curve = train_run(trainer, params, seed, args.chunk, run_fn, bar, names)
            wall = time.perf_counter() - start
            curves += [{"mode": mode, "seed": seed, **row} for row in curve]
            evaluation = summarize(env, params, scenarios, rollouts(env, params, scenarios, *policy_fn(trainer, state)))
            last = curve[-5:]
            finals.append(
                {
                    "mode": mode,
                    "seed": seed,
                    "train_wall_s": round(wall, 1),
                    **{f"final_return_{n}": float(np.mean([r[f"return_{n}"] for r in last])) for n in names},
                    "recovery_rate": evaluation["recovery_rate"],
                    "test_reward_mean": evaluation["reward_global"]["mean"],
                }
            )
            print(finals[-1], flush=True)
    write_csv(args.out / "curves.csv", curves)
    write_csv(args.out / "final.csv", finals)
    plot_curves(curves, names, args.out)
    outputs.write_json(
        args.out / "run.json", {"args": {k: str(v) for k, v in vars(args).items()}, "git_revision": ckpt.git_revision()}
    )
    print(f"wrote {args.out / 'curves.csv'}, {args.out / 'final.csv'} and the two figures")
    return 0


if __name__ == "__main__":
    sys.exit(main())
