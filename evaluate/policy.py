"""Evaluate a trained policy on the held-out test attacks, beside the grid without a controller.

    python -m evaluate.policy --policy ckpt/ [--cases 600] [--seed S] [--out DIR]

A case is *recovered* when, from 10 control steps after the attack instant (a coordinated attack's first one)
until the episode ends, every observed phase voltage stays inside +-band (1 %) of its pre-attack value (and,
for a family judged by ``voltage_and_frequency``, every GFM's frequency inside +-``frequency_band_hz``).
Writes ``summary.json`` (recovery rates, reward statistics, mean |action| before the attack) and the paper's
figures as PNG: the histogram of test rewards (Fig. 3a) and the bus 1, 4, 7 voltages with and without the
controller and the safety band (Figs. 3b, 4), for the case with the median controlled reward.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from jaxmg import cli, outputs, plots
from jaxmg.env.controllers import no_control
from jaxmg.env.recovery import RECOVERY_STEPS
from jaxmg.plots import plot_histogram
from jaxmg.runs import checkpoint as ckpt
from jaxmg.runs.evaluation import rollouts, summarize
from jaxmg.runs.trained import load_trained, policy_fn


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    parser.add_argument("--policy", type=Path, required=True, help="a training output folder (with checkpoints/)")
    parser.add_argument("--cases", type=cli.positive_int, default=600)
    parser.add_argument("--seed", type=int, help="test-case seed (default: the test distribution's own)")
    parser.add_argument("--out", type=Path, help="where to write the report (default: POLICY/evaluation)")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The flags, checked without writing anything: the policy is a training run, the report folder can be made."""
    args = build_parser().parse_args(argv)
    ckpt.check_run_folder(args.policy, "--policy")
    cli.check_output_folder(args.out or args.policy / "evaluation", "--out")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: evaluate(parse_args(argv)))


def evaluate(args: argparse.Namespace) -> int:
    if args.out is not None:  # a bad --out is reported before the policy is loaded
        cli.output_folder(args.out, "--out")
    case, env, params, trainer, state, step = load_trained(args.policy)
    out = cli.output_folder(args.out or args.policy / "evaluation", "--out")
    scenarios = env.config.test_attacks.sample(args.cases, seed=args.seed)
    controlled = rollouts(env, params, scenarios, *policy_fn(trainer, state))
    uncontrolled = rollouts(env, params, scenarios, *no_control(env))
    summary = {
        "policy": str(args.policy),
        "checkpoint_iteration": step,
        "cases": args.cases,
        "seed": env.config.test_attacks.seed if args.seed is None else args.seed,
        "recovery_rule": f"inside +-{float(params.band):.0%} from {RECOVERY_STEPS} control steps after the attack "
        "to the episode end",
        "controller": summarize(env, params, scenarios, controlled),
        "no_controller": summarize(env, params, scenarios, uncontrolled),
        "git_revision": ckpt.git_revision(),
    }
    outputs.write_json(out / "summary.json", summary)
    rewards = np.asarray(controlled.reward).sum(axis=(1, 2))
    plot_histogram(rewards, np.asarray(uncontrolled.reward).sum(axis=(1, 2)), out / "reward_histogram.png")
    median = int(np.argsort(rewards)[len(rewards) // 2])
    pick = jax.tree_util.tree_map(lambda x: x[median], (controlled, uncontrolled))
    gfm_numbers = tuple(g.number for g in case.gfms)
    with_agents, without = pick
    plots.gfm_bus_voltages(
        env,
        params,
        [("no controller", without, ":"), ("trained agents", with_agents, "-")],
        float(scenarios.first_start_s[median]),
        [f"bus {gfm_numbers[g]}" for g in env.agent_gfm_index],
        out / "bus_voltages.png",
        title=f"GFM-bus voltages of the median test case ({case.name}), with and without the trained agents",
    )
    c, u = summary["controller"], summary["no_controller"]
    print(
        f"{args.cases} test cases: recovered {c['recovery_rate']:.1%} with the agents, "
        f"{u['recovery_rate']:.1%} without; mean global reward {c['reward_global']['mean']:.3f} vs "
        f"{u['reward_global']['mean']:.3f}; mean |action| before the attack {c['mean_abs_action_before_attack']:.4f}"
    )
    print(f"wrote {out / 'summary.json'}, {out / 'reward_histogram.png'}, {out / 'bus_voltages.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
