"""``python -m train.experiments seeds``: N seeds per method, each method's seeds trained in one vmapped
program, every seed's deterministic policy evaluated on the evaluation suite, medians with 95 % intervals.

    python -m train.experiments seeds [--seeds 10] [--methods fed,decentralized,centralized]
                                      [--total-steps N] [--n-envs 256] [any train.fedsac training flag]
                                      [--cases N] [--out experiments/seeds/]

Training: every ``train.fedsac`` flag that shapes a run (``--n-envs``, ``--total-steps``, ``--buffer-size``,
``--batch-size`` ...) is taken from that command's own parser and turned into a ``TrainConfig`` by its own
``config_from_args``, so a training flag added there appears here; a method (``--methods``, names of
``trainer.MODES``) sets learners, aggregator and twin fraction, and the flags that name one run (``--seed``,
``--resume``, checkpoints) are left out. The seeds ``--first-seed`` ... of a method run together through
``jaxmg.rl.seeds.train_seeds``: seed k is the ``train.fedsac --seed k`` run up to the rounding of batched
kernels, which a long run amplifies as any SGD run does (the same distribution, not the same bits).

Memory: the replay buffer is per seed. Its capacity is ``min(--buffer-size, --total-steps)`` slots of 276 B
(three microgrids), so 1M env-steps (the paper preset's) hold ~0.28 GB per seed, ~2.8 GB for ten; the state of
one method's seeds is computed before training and a run needing more than half the machine's memory is
refused (lower ``--buffer-size`` or ``--seeds``). Only one method's buffers exist at a time.

Evaluation: each seed's deterministic policy (``jaxmg.runs.trained.policy_fn``, through ``rollouts``) on every
family of the suite (``jaxmg.runs.evaluation.family_inputs``; the figures are ``jaxmg.runs.suite.family_metrics``,
the normalised score ``normalised_scores`` against the grid without control), the seeds of a method vmapped
in one program per family.

Statistics: per method and family the median over seeds of the recovery rate and of the mean reward, with a
distribution-free confidence interval for the median from order statistics: ``[x_(k), x_(n+1-k)]`` with the
largest k for which the binomial(n, 1/2) tail gives coverage ``1 - 2 P(B <= k-1) >= 95 %``. The coverage
actually reached is reported. With n <= 8 seeds no narrower interval reaches 95 %: the interval is the full
range (``full_range``; with n <= 5 even the full range covers less than 95 %, e.g. 93.8 % for 5 seeds).

Writes ``seeds.json`` (configs, every seed's figures, curves, summaries), ``seeds.md`` and two figures:
``seeds_training_returns.png`` (median and 95 % band over seeds of the training return per method) and
``seeds_recovery.png`` (median recovery per family with interval bars, per method).
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
from tqdm import tqdm

from jaxmg import cli, outputs
from jaxmg.env.controllers import no_control
from jaxmg.env.environment import EnvParams, MicrogridEnv, make
from jaxmg.errors import UsageError
from jaxmg.grid.case import Case, load_case
from jaxmg.rl.seeds import select_seed, state_bytes, train_seeds
from jaxmg.rl.trainer import MODES, TrainConfig, Trainer, make_trainer
from jaxmg.runs import checkpoint as ckpt
from jaxmg.runs.evaluation import family_inputs, rollouts
from jaxmg.runs.suite import family_metrics, normalised_scores, out_of_vset_reach, suite_table
from jaxmg.runs.trained import policy_fn
from train import fedsac

METHODS = ("fed", "decentralized", "centralized")
LABELS = {"fed": "FedSAC", "decentralized": "decentralized SAC", "centralized": "centralized SAC"}
# train.fedsac flags that name one run or a method, not the training of every seed.
NOT_FORWARDED = {"help", "mode", "learners", "aggregator", "twin_fraction", "seed", "out", "resume", "checkpoint_every"}
CONFIDENCE = 0.95
MEMORY_SHARE = 0.5  # of the machine's memory, for one method's train states


def median_interval(values: Sequence[float], confidence: float = CONFIDENCE) -> dict:
    """The median of ``values`` (NaN dropped) and its distribution-free (order-statistic, binomial) interval.

    ``[x_(k), x_(n+1-k)]`` of the sorted values covers the population median with probability
    ``1 - 2 P(Binomial(n, 1/2) <= k - 1)``; k is the largest for which that is at least ``confidence``, else 1
    (the full range, whose coverage is then below ``confidence``)."""
    x = np.sort(np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float))
    n = len(x)
    if n == 0:
        return {"n": 0, "median": None, "low": None, "high": None, "coverage": None, "full_range": True}

    def coverage(k: int) -> float:
        return 1.0 - 2.0 * sum(math.comb(n, i) for i in range(k)) / 2.0**n

    k = 1
    while k + 1 <= (n + 1) // 2 and coverage(k + 1) >= confidence:
        k += 1
    return {
        "n": n,
        "median": float(np.median(x)),
        "low": float(x[k - 1]),
        "high": float(x[n - k]),
        "coverage": coverage(k),
        "full_range": k == 1,
    }


def add_flags(parser: argparse.ArgumentParser) -> None:
    """The seeds experiment's flags: train.fedsac's training flags (from its parser) and its own."""
    for action in fedsac.build_parser()._actions:
        if action.dest not in NOT_FORWARDED:
            parser._add_action(action)
    parser.add_argument("--seeds", type=cli.positive_int, default=10, help="seeds per method (default 10)")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument(
        "--methods",
        type=cli.name_list(tuple(MODES), "method"),
        default=METHODS,
        help="comma-separated names of trainer.MODES",
    )
    parser.add_argument("--cases", type=cli.positive_int, help="cases per family (default: each family's own)")
    parser.add_argument("--out", type=Path, default=Path("experiments/seeds"), help="report folder")


def configs(args: argparse.Namespace) -> dict[str, TrainConfig]:
    """One TrainConfig per method: ``train.fedsac.config_from_args`` with the method as ``--mode``."""
    out = {}
    for method in args.methods:
        run_args = argparse.Namespace(**{**vars(args), "mode": method, "learners": None, "aggregator": None})
        run_args.twin_fraction = None
        try:
            out[method] = fedsac.config_from_args(run_args)
        except UsageError as error:
            raise UsageError(f"{method}: {error}") from None
    return out


def check_args(args: argparse.Namespace) -> None:
    """The checks of ``parse_args`` (writing nothing): the training flags' own (through
    ``train.fedsac.config_from_args``), then every method's config."""
    fedsac.config_from_args(args)
    args.configs = configs(args)
    cli.check_output_folder(args.out, "--out")


def evaluate_seeds(env, params, case, trainer: Trainer, policies, n_seeds: int, cases: int | None) -> dict:
    """``{family: [family_metrics of seed k]}``: the seeds' deterministic policies (``policies``: the
    batched ``(agents, stats)``) in one vmapped program per family."""

    def seed_rollouts(family_params, scenarios):
        def one(agents, stats):
            state = _PolicyState(agents, stats)
            return rollouts(env, family_params, scenarios, *policy_fn(trainer, state))

        return jax.jit(jax.vmap(one))(*policies)

    table = {}
    for family in env.config.test_families:
        family_params, scenarios = family_inputs(params, family, cases)
        trajectory = seed_rollouts(family_params, scenarios)
        table[family.name] = [
            family_metrics(
                env, family_params, select_seed(trajectory, k), scenarios, case.base.frequency_hz, family.criterion
            )
            for k in range(n_seeds)
        ]
    return table


class _PolicyState:
    """What ``policy_fn`` reads of a train state: the agents and the observation statistics."""

    def __init__(self, agents, stats) -> None:
        self.agents, self.stats = agents, stats


def summarize(per_seed: dict[str, list[dict]], baseline: dict[str, dict], skip: Sequence[str] = ()) -> dict:
    """Per family the median recovery and mean reward with their intervals; per seed and overall the
    normalised score (against ``baseline``, the grid without control, per family; the families in ``skip``,
    out of every controller's reach, left out as in the suite's score)."""
    n = len(next(iter(per_seed.values())))
    scores = [
        normalised_scores({f: {"no control": baseline[f], "seed": rows[k]} for f, rows in per_seed.items()}, skip=skip)[
            "seed"
        ]
        for k in range(n)
    ]
    return {
        "families": {
            family: {
                "recovery_rate": median_interval([r["recovery_rate"] for r in rows]),
                "mean_reward": median_interval([r["mean_reward"] for r in rows]),
            }
            for family, rows in per_seed.items()
        },
        "normalised_score_per_seed": scores,
        "normalised_score": median_interval([s for s in scores if s is not None]),
    }


def _interval(s: dict, percent: bool = False) -> str:
    if s["median"] is None:
        return "-"
    f = (lambda v: f"{100 * v:.0f}") if percent else (lambda v: f"{v:.2f}")
    mark = "*" if s["full_range"] else ""
    return f"{f(s['median'])} [{f(s['low'])}, {f(s['high'])}]{mark}"


def markdown(report: dict) -> str:
    methods_ = list(report["methods"])
    first = report["methods"][methods_[0]]["summary"]
    lines = [
        f"# Seeds: {', '.join(LABELS.get(m, m) for m in methods_)}, {len(report['seeds'])} seeds each, "
        f"case {report['case']}",
        "",
        "Median over seeds [95 % distribution-free interval for the median, order statistics]; "
        "`*`: the interval is the full range of the seeds (too few seeds for a narrower one at 95 %).",
        "",
        "## Recovery rate [%]",
        "",
        "| family | no control | " + " | ".join(LABELS.get(m, m) for m in methods_) + " |",
        "|---" * (len(methods_) + 2) + "|",
    ]
    for family in first["families"]:
        cells = [
            _interval(report["methods"][m]["summary"]["families"][family]["recovery_rate"], True) for m in methods_
        ]
        base = report["no_control"][family]["recovery_rate"]
        lines.append(f"| {family} | {100 * base:.0f} | " + " | ".join(cells) + " |")
    lines += ["", "## Mean global episode reward", "", "| family | no control | "]
    lines[-1] += " | ".join(LABELS.get(m, m) for m in methods_) + " |"
    lines.append("|---" * (len(methods_) + 2) + "|")
    for family in first["families"]:
        cells = [_interval(report["methods"][m]["summary"]["families"][family]["mean_reward"]) for m in methods_]
        lines.append(f"| {family} | {report['no_control'][family]['mean_reward']:.2f} | " + " | ".join(cells) + " |")
    lines += ["", "## Normalised score (0 = no control, 1 = perfect)", ""]
    for m in methods_:
        lines.append(f"- {LABELS.get(m, m)}: {_interval(report['methods'][m]['summary']['normalised_score'])}")
    lines += ["", "## Training", ""]
    for m in methods_:
        t = report["methods"][m]["training"]
        lines.append(
            f"- {LABELS.get(m, m)}: {t['seeds']} seeds in one program, compile {t['compile_s']:.1f} s, "
            f"run {t['run_s']:.1f} s, {t['env_steps_per_s']:,.0f} env-steps/s over all seeds, "
            f"state {t['state_bytes_per_seed'] / 1e6:.1f} MB per seed"
        )
    return "\n".join(lines) + "\n"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_curves(report: dict, path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    for method, data in report["methods"].items():
        curve = data["curve"]
        steps = np.asarray(curve["env_steps"])
        stats = [median_interval(column) for column in np.asarray(curve["return_per_seed"], dtype=float)]
        keep = np.array([s["median"] is not None for s in stats])
        if not keep.any():
            continue
        median = np.array([s["median"] for s in stats if s["median"] is not None])
        low = np.array([s["low"] for s in stats if s["median"] is not None])
        high = np.array([s["high"] for s in stats if s["median"] is not None])
        (line,) = ax.plot(steps[keep], median, marker=".", label=f"{LABELS.get(method, method)} (median)")
        ax.fill_between(steps[keep], low, high, alpha=0.2, color=line.get_color())
    ax.set_xlabel("env-steps per seed (all environments)")
    ax.set_ylabel("episode return, sum over agents [-]")
    ax.set_title(f"Training return over {len(report['seeds'])} seeds: median and 95 % interval for the median")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    outputs.save_figure(fig, path)
    plt.close(fig)


def plot_recovery(report: dict, path: Path) -> None:
    plt = _plt()
    methods_ = list(report["methods"])
    families = list(report["no_control"])
    x = np.arange(len(families))
    width = 0.8 / (len(methods_) + 1)
    fig, ax = plt.subplots(figsize=(max(7.0, 1.1 * len(families)), 4.5))
    base = [100 * report["no_control"][f]["recovery_rate"] for f in families]
    ax.bar(x - 0.4 + width / 2, base, width, color="0.7", label="no control")
    for j, method in enumerate(methods_):
        rows = [report["methods"][method]["summary"]["families"][f]["recovery_rate"] for f in families]
        median = np.array([100 * r["median"] for r in rows])
        errors = np.array([[median[i] - 100 * r["low"], 100 * r["high"] - median[i]] for i, r in enumerate(rows)]).T
        ax.bar(x - 0.4 + width * (j + 1.5), median, width, yerr=errors, capsize=3, label=LABELS.get(method, method))
    ax.set_xticks(x, families, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("recovered test attacks [%]")
    ax.set_ylim(0, 105)
    ax.set_title(
        f"Recovery per family: median over {len(report['seeds'])} seeds, bars the 95 % interval for the median"
    )
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    outputs.save_figure(fig, path)
    plt.close(fig)


def _memory() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def run(args: argparse.Namespace) -> int:
    """Train every method on every seed, evaluate each seed's agents on the test families against no control,
    and write the report (``seeds.json`` after each method, then ``seeds.md`` and the two figures)."""
    case = load_case(args.case)
    env, params = make(case)
    trainers, sizes = _checked_trainers(args, case, env, params)
    out = cli.output_folder(args.out, "--out")
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    print(f"no control on {len(env.config.test_families)} families", flush=True)
    baseline = {
        f: rows["no control"]
        for f, rows in suite_table(env, params, case, {"no control": no_control(env)}, args.cases).items()
    }
    report: dict = {
        "case": case.name,
        "seeds": seeds,
        "confidence": CONFIDENCE,
        "interval": "distribution-free interval for the median from order statistics (binomial(n, 1/2))",
        "no_control": baseline,
        "methods": {},
        "git_revision": ckpt.git_revision(),
    }
    out_of_reach = [family.name for family in env.config.test_families if out_of_vset_reach(family)]
    for method, trainer in trainers.items():
        report["methods"][method] = _method_report(
            args, case, params, method, trainer, seeds, sizes[method], baseline, out_of_reach
        )
        outputs.write_json(out / "seeds.json", report)  # a method at a time: a later failure keeps the earlier ones
    outputs.write_text(out / "seeds.md", markdown(report))
    plot_curves(report, out / "seeds_training_returns.png")
    plot_recovery(report, out / "seeds_recovery.png")
    print(markdown(report))
    print(
        f"wrote {out / 'seeds.json'}, {out / 'seeds.md'}, {out / 'seeds_training_returns.png'}, "
        f"{out / 'seeds_recovery.png'}"
    )
    return 0


def _checked_trainers(
    args: argparse.Namespace, case: Case, env: MicrogridEnv, params: EnvParams
) -> tuple[dict[str, Trainer], dict[str, int]]:
    """Each method's trainer and the bytes of one seed's train state, refused (:class:`UsageError`) where the
    case has no test families, no episode would end, or the seeds' states would not fit in memory."""
    if not env.config.test_families:
        raise UsageError(f"--case {case.name}: its environment.toml has no [test_families.<name>] tables")
    length = next(iter(args.configs.values()))  # every method's n_envs and total_env_steps
    if length.iterations < env.config.episode_steps:  # no episode would end: no curve to draw
        raise UsageError(
            f"--total-steps {length.total_env_steps}: with --n-envs {length.n_envs} no {env.config.episode_steps}-step "
            f"episode ends; need at least {env.config.episode_steps * length.n_envs}"
        )
    trainers = {m: make_trainer(case, c, base=(env, params))[0] for m, c in args.configs.items()}
    sizes = {m: state_bytes(t, params) for m, t in trainers.items()}
    memory = _memory()
    for method, size in sizes.items():
        if memory and size * args.seeds > MEMORY_SHARE * memory:
            raise UsageError(
                f"--seeds {args.seeds}: {method}'s train states need {size * args.seeds / 1e9:.1f} GB, more than "
                f"{MEMORY_SHARE:.0%} of this machine's {memory / 1e9:.1f} GB: lower --buffer-size or --seeds"
            )
    return trainers, sizes


def _method_report(
    args: argparse.Namespace,
    case: Case,
    params: EnvParams,
    method: str,
    trainer: Trainer,
    seeds: list[int],
    size: int,
    baseline: dict,
    out_of_reach: list[str],
) -> dict[str, Any]:
    """One method's entry of the report: trained on every seed, each seed's agents evaluated, summarised
    against no control (its median normalised score printed)."""
    config = trainer.config
    description = f"{method} x{len(seeds)} seeds x{config.n_envs} envs"
    start = time.perf_counter()
    with tqdm(total=config.iterations, unit="it", desc=description, disable=args.quiet) as bar:
        result = train_seeds(trainer, params, seeds, args.chunk, progress=bar.update)
    wall = time.perf_counter() - start
    policies = (result.state.agents, result.state.stats)
    del result.state  # the seeds' replay buffers go before the next method's
    per_seed = evaluate_seeds(trainer.deployed_env, params, case, trainer, policies, len(seeds), args.cases)
    summary = summarize(per_seed, baseline, out_of_reach)
    score = summary["normalised_score"]
    print(
        f"{LABELS.get(method, method)}: median normalised score {_interval(score)} over {len(seeds)} seeds "
        f"(trained in {wall:.0f} s)",
        flush=True,
    )
    return {
        "config": ckpt.config_to_json(config),
        "training": {
            "seeds": len(seeds),
            "compile_s": round(result.compile_s, 2),
            "run_s": round(result.run_s, 2),
            "wall_s": round(wall, 2),
            "env_steps_per_s": len(seeds) * config.iterations * config.n_envs / result.run_s,
            "state_bytes_per_seed": size,
            "max_nonconverged_share": float(result.nonconverged.max()),
        },
        "curve": {
            "env_steps": result.env_steps,
            "return_per_seed": [[_finite(v) for v in row] for row in result.returns.sum(axis=2)],
        },
        "per_seed": per_seed,
        "summary": summary,
    }


def _finite(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


__all__ = ["METHODS", "add_flags", "check_args", "evaluate_seeds", "median_interval", "run", "summarize"]
