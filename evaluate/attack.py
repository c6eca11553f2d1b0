"""Worst-case attacks by gradient through the grid, against trained policies and the reference controllers.

    python -m evaluate.attack [--policy ckpt/ ...] [--controller integral|plain-integral|consensus ...]
                           [--external MODULE:FACTORY ...] [--baselines B.json]
                           [--budget NAME ...] [--coordinated] [--cases 32] [--steps 60] [--restarts 4]
                           [--out attack/]
                           [--tolerable-set [--magnitudes 0.01,0.02,0.03,0.05] [--rates 0.02,0.05,0.1,0.2,inf]
                                            [--sensor-magnitudes 0.001,0.002,0.003,0.005,0.008]
                                            [--set-cases 16]]

For every named budget of the case (``[attack_budgets.<name>]`` in its ``environment.toml``; ``--budget``
picks some; ``--coordinated`` opens each to every GFM) and every controller (each ``--policy`` run as deployed,
each ``--external`` third-party policy, and each ``--controller`` at the gains and alarm of ``--baselines``, the
file ``evaluate.tune_baselines`` writes),
the search of :mod:`jaxmg.env.adversary` looks for the worst attack on each of ``--cases`` held-out test cases
(drawn from ``[test_attacks]`` with its own seed, or ``--seed``) and reports the recovery under the worst
attacks found beside the recovery under random attacks of the same budget (the search's unoptimised starts),
with the seconds the search took.

With ``--tolerable-set`` it also maps each controller's *tolerable attack set*: the worst-case recovery over a
grid of Vset budgets (magnitude x rate) and of sensor budgets (magnitude), as one heat map per controller, and
the frontier of every controller on one figure (per rate, the largest magnitude whose worst-case recovery is
at least ``--tolerated`` (90 %)).

Writes ``attack.json`` (every figure), ``worst_<budget>_<controller>.png`` (the GFM-bus voltages of the case
whose worst attack hurt most, under it and under the test case's own attack), ``worst_<budget>_<controller>.json``
(every case's worst attack, its sequences and verdict: what ``python -m validate.gridlabd attacks --policy RUN --attacks
FILE`` replays on GridLAB-D) and, with the set,
``tolerable_<controller>.png`` and ``tolerable_frontier.png``. An attack whose episode failed to solve is
counted apart (``worst_case_failed_solves``), never as a broken case.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from evaluate.benchmark import EXTERNAL_PREFIX, add_controller_arguments, check_controller_arguments, load_controllers
from jaxmg import cli, outputs, plots
from jaxmg.env.adversary import (
    AttackBudget,
    SearchResult,
    attack_search,
    budget_grid,
    load_attack_budgets,
    search_grid,
    searched_scenario,
    summary,
)
from jaxmg.env.attacks import scenario_row
from jaxmg.env.oracle import best_corrections
from jaxmg.env.rollout import run_episode
from jaxmg.errors import UsageError
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, Case, load_case
from jaxmg.runs import checkpoint as ckpt
from jaxmg.runs.baselines import PLAIN_INTEGRAL
from jaxmg.runs.evaluation import recovered
from jaxmg.runs.suite import ORACLE_SEED

# --controller choices and the baseline each names (jaxmg.runs.baselines.baseline_controllers): the integral and
# consensus controllers at --baselines' gains, and the plain integral controller (the default gain, always
# armed; the same as "integral" without --baselines).
BASELINES = {"integral": "integral (", "plain-integral": f"{PLAIN_INTEGRAL} (", "consensus": "consensus ("}
DEFAULT_MAGNITUDES = (0.01, 0.02, 0.03, 0.05)
DEFAULT_RATES = (0.02, 0.05, 0.1, 0.2, math.inf)
DEFAULT_SENSOR_MAGNITUDES = (0.001, 0.002, 0.003, 0.005, 0.008)
SEARCH_SEED = 0  # the searches' random restarts: a search, not a draw of cases


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    add_controller_arguments(parser)  # --policy (repeatable), --case, --baselines
    parser.add_argument(
        "--controller",
        action="append",
        default=[],
        choices=tuple(BASELINES),
        help="a reference controller (repeatable): integral and consensus at --baselines' gains and alarm "
        "(integral brings plain-integral beside it), plain-integral at the default gain, always armed",
    )
    parser.add_argument("--budget", action="append", default=[], help="a named budget of the case (repeatable)")
    parser.add_argument(
        "--coordinated",
        action="store_true",
        help="let the set-point offsets of every named budget (and of the Vset grid) reach every GFM over the "
        "case's attack window",
    )
    parser.add_argument("--cases", type=cli.positive_int, default=32, help="test cases per search (default 32)")
    parser.add_argument(
        "--seed", type=cli.non_negative_int, help="draw the cases from this seed (default: the test seed)"
    )
    parser.add_argument("--steps", type=cli.positive_int, default=60, help="PGD steps per restart (default 60)")
    parser.add_argument("--restarts", type=cli.positive_int, default=4, help="starts per case (default 4)")
    parser.add_argument(
        "--oracle-steps",
        type=cli.non_negative_int,
        default=0,
        help="gradient steps of the clairvoyant oracle on each worst attack a controller did not recover: is it "
        "recoverable within the owners' authority at all? (default 0: not asked)",
    )
    parser.add_argument(
        "--tolerable-set",
        nargs="?",
        const="both",
        choices=("both", "v_set", "sensor"),
        help="also map the tolerable attack set: Vset and sensor budgets (both, the default), or one of them",
    )
    magnitudes = cli.number_list(positive=True)
    parser.add_argument("--magnitudes", type=magnitudes, default=DEFAULT_MAGNITUDES, help="Vset grid, pu")
    rates = cli.number_list(positive=True, infinite=True)
    parser.add_argument("--rates", type=rates, default=DEFAULT_RATES, help="rate grid, pu/s (inf allowed)")
    parser.add_argument("--sensor-magnitudes", type=magnitudes, default=DEFAULT_SENSOR_MAGNITUDES, help="pu")
    parser.add_argument(
        "--set-cases", type=cli.positive_int, default=16, help="test cases per budget of the tolerable set (default 16)"
    )
    parser.add_argument("--tolerated", type=float, default=0.9, help="worst-case recovery a budget must keep")
    parser.add_argument("--out", type=Path, default=Path("attack"), help="report folder (default attack/)")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The flags, checked without writing anything."""
    args = build_parser().parse_args(argv)
    if not args.policy and not args.controller and not args.external:
        raise UsageError("--policy/--controller/--external: name at least one controller to attack")
    check_controller_arguments(args)  # the runs and the gains (args.gains)
    args.budgets = chosen_budgets(attacked_case(args), args.budget)  # before any environment is built
    if args.coordinated:
        sensor_only = [name for name, b in args.budgets.items() if not (b.v_set_pu or b.p_set_pu)]
        if sensor_only:
            raise UsageError(f"--coordinated: budget {sensor_only[0]} has no set-point offsets to coordinate")
        args.budgets = {f"{name}_coordinated": b.replace(coordinated=True) for name, b in args.budgets.items()}
    if not 0.0 < args.tolerated <= 1.0:
        raise UsageError(f"--tolerated {args.tolerated}: must be a share in (0, 1]")
    cli.check_output_folder(args.out, "--out")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: attack(parse_args(argv)))


def load_targets(args: argparse.Namespace):
    """The case, its absolute-action environment and params (the oracle's), the controllers to attack, ``name:
    (env, params, (policy, carry))``, each as deployed (the ``--policy`` runs, the ``--external`` policies, then
    the ``--controller`` baselines: :func:`evaluate.benchmark.load_controllers`), and which run each trained
    controller is, ``name: (folder, checkpoint iteration)``."""
    case, env, params, controllers = load_controllers(args)
    names = list(controllers)
    external = [n for n in names if n.startswith(EXTERNAL_PREFIX)]  # load_controllers puts them last
    trained = names[: len(names) - len(external)]
    runs = trained[len(trained) - len(args.policy) :]
    chosen = chosen_baselines(names, args.controller)
    sources = {name: (policy, ckpt.latest_record(policy)[0]) for name, policy in zip(runs, args.policy, strict=True)}
    return case, (env, params), {name: controllers[name] for name in runs + external + chosen}, sources


def chosen_baselines(names: Sequence[str], flags: Sequence[str]) -> list[str]:
    """The controllers among ``names`` that the ``--controller`` ``flags`` name (:data:`BASELINES`), in order,
    each once. The tuned integral controller brings the plain one beside it (each is stronger somewhere);
    without --baselines the two are one controller."""
    chosen = []
    for flag in flags:
        for choice in ["integral", "plain-integral"] if flag == "integral" else [flag]:
            prefixes = [BASELINES[choice]] + ([BASELINES["integral"]] if choice == "plain-integral" else [])
            chosen.append(next(n for prefix in prefixes for n in names if n.startswith(prefix)))
    return list(dict.fromkeys(chosen))


def attacked_case(args: argparse.Namespace) -> Case:
    """The case the controllers run on: the first run's recorded case, else ``--case`` (read, not built)."""
    if args.policy:
        _, record = ckpt.latest_record(args.policy[0])
        return ckpt.recorded_case(record, args.policy[0])
    return load_case(args.case or DEFAULT_ISLANDED_CASE)


def chosen_budgets(case: Case, names: Sequence[str]) -> dict[str, AttackBudget]:
    budgets = load_attack_budgets(case)
    if not budgets:
        raise UsageError(f"--budget: the case {case.name} has no [attack_budgets.<name>] tables")
    unknown = [n for n in names if n not in budgets]
    if unknown:
        raise UsageError(f"--budget {unknown[0]}: not one of the case's budgets {sorted(budgets)}")
    return {n: budgets[n] for n in (names or budgets)}


def attack(args: argparse.Namespace) -> int:
    case, grid, targets, sources = load_targets(args)
    budgets = args.budgets
    out = cli.output_folder(args.out, "--out")
    key = jax.random.key(SEARCH_SEED)
    options = {"steps": args.steps, "restarts": args.restarts}
    report: dict = {
        "case": case.name,
        "cases": args.cases,
        "seed": args.seed,
        "steps": args.steps,
        "restarts": args.restarts,
        "set_cases": args.set_cases if args.tolerable_set else None,
        "budgets": {n: b.describe() for n, b in budgets.items()},
        "results": {},
        "git_revision": ckpt.git_revision(),
    }
    gfm_numbers = tuple(g.number for g in case.gfms)
    print(
        f"compiling and running {len(budgets) * len(targets)} attack searches: {_count(len(budgets), 'budget')} x "
        f"{_count(len(targets), 'controller')} (each search compiles its program before it runs)",
        flush=True,
    )
    with tqdm(total=len(budgets) * len(targets), desc="attack searches", unit="search") as bar:
        for budget_name, budget in budgets.items():
            report["results"][budget_name] = {}
            for name, (env, params, (policy, carry)) in targets.items():
                cases = env.config.test_attacks.sample(args.cases, seed=args.seed)

                def one(scenario, k, env=env, params=params, policy=policy, carry=carry, budget=budget):
                    return attack_search(env, params, scenario, policy, carry, budget, k, **options)

                started = time.perf_counter()
                result = jax.jit(jax.vmap(one))(cases, jax.random.split(key, args.cases))
                jax.block_until_ready(result.objective)
                figures = summary(result) | {"search_seconds": time.perf_counter() - started}
                if args.oracle_steps:
                    figures |= oracle_verdict(*grid, cases, result, budget, args.oracle_steps)
                report["results"][budget_name][name] = figures
                plot_worst(env, params, cases, result, (policy, carry), budget, gfm_numbers, out, budget_name, name)
                attacks = {"budget": budget_name, "budget_description": budget.describe(), **options}
                attacks |= {"controller": name, "case": case.name, "attacks": worst_attacks(cases, result, budget)}
                if name in sources:
                    folder, iteration = sources[name]
                    attacks |= {"policy": str(folder.resolve()), "checkpoint_iteration": iteration}
                outputs.write_json(out / f"worst_{budget_name}_{_slug(name)}.json", attacks)
                bar.set_postfix_str(
                    f"{budget_name} / {name}: worst {figures['worst_case_recovery']:.0%}, "
                    f"random {figures['random_recovery']:.0%}"
                )
                bar.update()
    if args.tolerable_set:
        report["tolerable_set"] = tolerable_set(args, targets, key, options, out)
    outputs.write_json(out / "attack.json", report)
    print(markdown(report))
    print(f"wrote {out / 'attack.json'} and the figures in {out}")
    return 0


def oracle_verdict(env, params, cases, result: SearchResult, budget: AttackBudget, steps: int) -> dict[str, int]:
    """Whether the worst attacks a controller did not recover are recoverable at all: the clairvoyant oracle
    (:mod:`jaxmg.env.oracle`, ``steps`` Adam steps, 2 restarts) on each, in the absolute-action ``env`` without
    the alarm, the attack's set-point sequences fixed as found (they do not adapt to its corrections; false
    data on the meters does not reach the open-loop oracle)."""
    missed = np.flatnonzero(~np.asarray(result.recovered))
    if not missed.size:
        return {"oracle_searched": 0, "oracle_recovered": 0}
    base = searched_scenario(cases, budget).take(missed)
    sequences = jax.tree_util.tree_map(lambda leaf: leaf[missed], result.sequences)

    def search(scenario, attack, key):
        attacked = dataclasses.replace(params, attack_sequences=attack)
        return best_corrections(env, attacked, scenario, key, steps=steps).trajectory

    keys = jax.random.split(jax.random.key(ORACLE_SEED), missed.size)
    trajectory = jax.jit(jax.vmap(search))(base, sequences, keys)
    return {
        "oracle_searched": int(missed.size),
        "oracle_recovered": int(recovered(env, params, trajectory, base).sum()),
    }


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name.split(" (")[0]).strip("_")


def worst_attacks(cases, result: SearchResult, budget: AttackBudget) -> list[dict]:
    """Per case, the worst attack found, as ``validate.gridlabd attacks --attacks`` replays it: the scenario its
    sequences add to (:func:`jaxmg.env.adversary.searched_scenario`), the sequences of the channels the budget
    opens (pu; Vset and Pset per interval and GFM, false data per reading, owner, inverter and phase) and the
    search's verdict by the exact rule."""
    base = searched_scenario(cases, budget)
    widths = {"v_set": budget.v_set_pu, "p_set": budget.p_set_pu, "sensor": budget.sensor_pu}
    opened = [channel for channel, width in widths.items() if width > 0]
    rows = []
    for k in range(len(cases)):
        row = {"case": k, "scenario": scenario_row(base.take(k)), "objective": float(result.objective[k])}
        row |= {flag: bool(getattr(result, flag)[k]) for flag in ("recovered", "converged", "stealthy")}
        row |= {channel: np.asarray(getattr(result.sequences, channel)[k]).tolist() for channel in opened}
        rows.append(row)
    return rows


def plot_worst(env, params, cases, result, controller, budget, gfm_numbers, out: Path, budget_name, name) -> None:
    """The GFM-bus voltages of the case whose worst attack hurt most (largest surrogate among the solved
    ones): under the test case's own attack and under the worst attack found."""
    objective = np.where(np.asarray(result.converged), np.asarray(result.objective), -np.inf)
    worst = int(np.argmax(objective))
    scenario = cases.take(worst)
    under_worst = jax.tree_util.tree_map(lambda leaf: leaf[worst], result.trajectory)
    plots.gfm_bus_voltages(
        env,
        params,
        [
            ("the test case's own attack", run_episode(env, params, scenario, *controller), ":"),
            ("worst found", under_worst, "-"),
        ],
        float(scenario.first_start_s),
        [f"bus {gfm_numbers[g]}" for g in env.agent_gfm_index],
        out / f"worst_{budget_name}_{_slug(name)}.png",
        f"{name}: worst attack within {budget.describe()} (case {worst})",
    )


def tolerable_set(args, targets, key, options, out: Path) -> dict:
    """Per controller: the worst-case (and random) recovery over the Vset grid (magnitude x rate) and over
    the sensor magnitudes, with the frontier, and the figures."""
    grids = {
        "v_set": [
            AttackBudget(v_set_pu=m, rate_pu_per_s=r, coordinated=args.coordinated)
            for m in args.magnitudes
            for r in args.rates
        ],
        "sensor": [AttackBudget(sensor_pu=m) for m in args.sensor_magnitudes],
    }
    if args.tolerable_set != "both":
        grids = {args.tolerable_set: grids[args.tolerable_set]}
    found: dict = {}
    sizes = ", ".join(f"{label} {_count(len(grid), 'budget')}" for label, grid in grids.items())
    print(
        f"compiling and running the tolerable sets: {_count(len(grids), 'grid')} x "
        f"{_count(len(targets), 'controller')} ({sizes}; each grid compiles its program before it runs)",
        flush=True,
    )
    with tqdm(total=len(grids) * len(targets), desc="tolerable sets", unit="grid") as bar:
        for name, (env, params, (policy, carry)) in targets.items():
            cases = env.config.test_attacks.sample(args.set_cases, seed=args.seed)
            rows = {}
            for label, grid in grids.items():
                started = time.perf_counter()
                result = search_grid(env, params, cases, policy, carry, budget_grid(grid), key, **options)
                jax.block_until_ready(result.objective)
                per_budget = [
                    summary(jax.tree_util.tree_map(lambda leaf, k=k: leaf[k], result)) for k in range(len(grid))
                ]
                rows[label] = {"seconds": time.perf_counter() - started, "budgets": per_budget}
                bar.update()
            found[name] = {
                "failed_solves": sum(r["worst_case_failed_solves"] for part in rows.values() for r in part["budgets"]),
                "search_seconds": sum(part["seconds"] for part in rows.values()),
            }
            if "v_set" in rows:
                worst_v = np.array([r["worst_case_recovery"] for r in rows["v_set"]["budgets"]]).reshape(
                    len(args.magnitudes), len(args.rates)
                )
                random_v = np.array([r["random_recovery"] for r in rows["v_set"]["budgets"]]).reshape(worst_v.shape)
                found[name] |= {
                    "magnitudes_pu": list(args.magnitudes),
                    "rates_pu_per_s": [r if math.isfinite(r) else "inf" for r in args.rates],
                    "v_set_worst_case_recovery": worst_v.tolist(),
                    "v_set_random_recovery": random_v.tolist(),
                    "v_set_frontier_pu": frontier(worst_v, args.magnitudes, args.tolerated),
                }
            if "sensor" in rows:
                worst_s = np.array([r["worst_case_recovery"] for r in rows["sensor"]["budgets"]])
                found[name] |= {
                    "sensor_magnitudes_pu": list(args.sensor_magnitudes),
                    "sensor_worst_case_recovery": worst_s.tolist(),
                    "sensor_random_recovery": [r["random_recovery"] for r in rows["sensor"]["budgets"]],
                    "sensor_worst_case_settled_max_pu": [
                        r["worst_case_settled_max_pu"] for r in rows["sensor"]["budgets"]
                    ],
                    "sensor_tolerated_pu": frontier(worst_s[:, None], args.sensor_magnitudes, args.tolerated)[0],
                }
            plot_tolerable(found[name], name, args.tolerated, out / f"tolerable_{_slug(name)}.png")
    plot_frontiers(found, args.tolerated, out / "tolerable_frontier.png")
    return found


def frontier(worst: np.ndarray, magnitudes: Sequence[float], tolerated: float) -> list[float]:
    """Per column (a rate): the largest magnitude up to which every magnitude keeps ``tolerated`` worst-case
    recovery (0 if even the smallest does not)."""
    order = np.argsort(magnitudes)
    largest = []
    for column in worst.T:
        kept = 0.0
        for k in order:
            if not column[k] >= tolerated:
                break
            kept = float(magnitudes[k])
        largest.append(kept)
    return largest


def _vset_heatmap(ax, fig, row: dict) -> None:
    worst = 100 * np.array(row["v_set_worst_case_recovery"])
    image = ax.imshow(worst, cmap="RdYlGn", vmin=0, vmax=100, aspect="auto", origin="lower")
    for i in range(worst.shape[0]):
        for j in range(worst.shape[1]):
            ax.text(j, i, f"{worst[i, j]:.0f}", ha="center", va="center", fontsize=8)
    ax.set_xticks(range(worst.shape[1]), [str(r) for r in row["rates_pu_per_s"]])
    ax.set_yticks(range(worst.shape[0]), [f"{m:.0%}" for m in row["magnitudes_pu"]])
    ax.set_xlabel("largest rate of the Vset offset [pu/s]")
    ax.set_ylabel("largest |Vset offset| [pu]")
    ax.set_title("worst-case recovery [%], Vset attacks", fontsize=9)
    fig.colorbar(image, ax=ax, label="recovered [%]")


def _sensor_axes(ax, tolerated: float) -> None:
    ax.axhline(100 * tolerated, color="k", linestyle="--", linewidth=0.7, label=f"{tolerated:.0%}")
    ax.set_xlabel("largest |false datum| on a reading [% of V]")
    ax.set_ylabel("recovered [%]")
    ax.set_ylim(-5, 105)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def _finish(fig, title: str, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    outputs.save_figure(fig, path)
    plt.close(fig)


def plot_tolerable(row: dict, name: str, tolerated: float, path: Path) -> None:
    """One controller's tolerable set: the Vset heat map and the sensor curve, whichever were mapped."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    parts = [p for p in ("v_set", "sensor") if f"{p}_worst_case_recovery" in row]
    widths = [3 if p == "v_set" else 1.6 for p in parts]
    fig, axes = plt.subplots(1, len(parts), figsize=(2 + 2.7 * sum(widths), 3.6), gridspec_kw={"width_ratios": widths})
    for ax, part in zip(np.atleast_1d(axes), parts, strict=True):
        if part == "v_set":
            _vset_heatmap(ax, fig, row)
        else:
            x = [100 * m for m in row["sensor_magnitudes_pu"]]
            ax.plot(x, 100 * np.array(row["sensor_worst_case_recovery"]), "o-", label="worst case")
            ax.plot(x, 100 * np.array(row["sensor_random_recovery"]), "s:", label="random")
            ax.set_title("sensor attacks", fontsize=9)
            _sensor_axes(ax, tolerated)
    _finish(fig, f"tolerable attack set: {name}", path)


def plot_frontiers(found: dict, tolerated: float, path: Path) -> None:
    """Every controller on one figure: its Vset frontier (per rate, the largest magnitude kept at
    ``tolerated``) and its worst-case recovery under sensor attacks, whichever were mapped."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(found.values())
    parts = [p for p in ("v_set", "sensor") if all(f"{p}_worst_case_recovery" in r for r in rows)]
    fig, axes = plt.subplots(1, len(parts), figsize=(6 * len(parts), 3.8))
    for ax, part in zip(np.atleast_1d(axes), parts, strict=True):
        for k, (name, row) in enumerate(found.items()):
            if part == "v_set":
                x = np.arange(len(row["rates_pu_per_s"]))
                ax.plot(x + 0.04 * k, [100 * m for m in row["v_set_frontier_pu"]], "o-", label=name)
                ax.set_xticks(x, [str(r) for r in row["rates_pu_per_s"]])
            else:
                x = [100 * m for m in row["sensor_magnitudes_pu"]]
                ax.plot(x, 100 * np.array(row["sensor_worst_case_recovery"]), "o-", label=name)
        if part == "v_set":
            ax.set_xlabel("largest rate of the Vset offset [pu/s]")
            ax.set_ylabel(f"largest |Vset offset| kept at {tolerated:.0%} [%]")
            ax.set_title("Vset attacks: the frontier of each tolerable set", fontsize=9)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        else:
            ax.set_title("sensor attacks: worst-case recovery", fontsize=9)
            _sensor_axes(ax, tolerated)
    _finish(fig, f"tolerable attack sets (worst-case recovery of at least {tolerated:.0%})", path)


def markdown(report: dict) -> str:
    lines = [f"# Worst-case attacks, {report['cases']} test cases, {report['steps']} steps x {report['restarts']}", ""]
    controllers = list(next(iter(report["results"].values())).keys())
    lines.append("| budget | " + " | ".join(controllers) + " |")
    lines.append("|---" * (len(controllers) + 1) + "|")
    for budget, rows in report["results"].items():
        cells = [
            f"worst {r['worst_case_recovery']:.0%} / random {r['random_recovery']:.0%} ({r['search_seconds']:.0f} s)"
            + (f"; oracle {r['oracle_recovered']} of {r['oracle_searched']}" if "oracle_searched" in r else "")
            for r in (rows[c] for c in controllers)
        ]
        lines.append(f"| {budget}: {report['budgets'][budget]} | " + " | ".join(cells) + " |")
    for name, row in report.get("tolerable_set", {}).items():
        parts = []
        if "v_set_frontier_pu" in row:
            pairs = zip(row["rates_pu_per_s"], row["v_set_frontier_pu"], strict=True)
            parts.append("Vset frontier (rate pu/s: magnitude) " + ", ".join(f"{r}: {m:.0%}" for r, m in pairs))
        if "sensor_tolerated_pu" in row:
            parts.append(f"sensor attacks tolerated up to {row['sensor_tolerated_pu']:.1%}")
        lines.append(f"\n{name}: " + "; ".join(parts))
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
