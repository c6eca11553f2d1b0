"""Evaluate a trained policy on the held-out test attacks, beside the grid without a controller.

    python -m train.evaluate --policy ckpt/ [--cases 600] [--seed S] [--out DIR]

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
import jax.numpy as jnp
import numpy as np

from jaxmg import cli, plots
from jaxmg.env.attacks import AttackScenario
from jaxmg.env.controllers import no_control
from jaxmg.env.environment import EnvParams, MicrogridEnv
from jaxmg.env.recovery import RECOVERY_STEPS, frequency_inside_band, recovered_mask
from jaxmg.env.rollout import Trajectory, run_episode
from jaxmg.grid.case import Case
from jaxmg.rl.trainer import Trainer, TrainState, make_trainer
from train import checkpoint as ckpt


def criterion_inside(
    env: MicrogridEnv, trajectory: Trajectory, criterion: str = "voltage", base_hz: float | None = None
) -> np.ndarray | None:
    """(cases, T) bool: what ``criterion`` judges besides the voltage band (None for ``"voltage"``); the frequency
    band is the case's ``[evaluation] frequency_band_hz``, around ``base_hz``."""
    if criterion == "voltage":
        return None
    if criterion != "voltage_and_frequency" or env.config.frequency_band_hz is None or base_hz is None:
        raise ValueError(f"criterion {criterion!r} needs the case's frequency band and base frequency")
    return frequency_inside_band(np.asarray(trajectory.frequency), base_hz, env.config.frequency_band_hz)


def recovered(
    env: MicrogridEnv,
    params: EnvParams,
    trajectory: Trajectory,
    scenario: AttackScenario,
    criterion: str = "voltage",
    base_hz: float | None = None,
) -> np.ndarray:
    """(cases,) bool: the recovery rule on JAX rollouts (a case whose solve failed is not recovered), judged by
    ``criterion`` (``"voltage"``, or ``"voltage_and_frequency"`` with the case's base frequency ``base_hz``)."""
    ratio = np.asarray(trajectory.voltage / params.v_steady)  # (cases, T, agents, 3, 3)
    inside = recovered_mask(
        ratio,
        np.asarray(scenario.first_start_s),
        env.config.control_interval_s,
        float(params.band),
        criterion_inside(env, trajectory, criterion, base_hz),
    )
    return inside & np.all(np.asarray(trajectory.converged), axis=1)


def load_trained(policy: Path) -> tuple[Case, MicrogridEnv, EnvParams, Trainer, TrainState, int]:
    """The case, environment, trainer and restored state of a training folder, read without writing to it
    (raises CheckpointError). The case comes from the folder the run recorded, so a user's own case works."""
    step, record = ckpt.latest_record(policy)
    case = ckpt.recorded_case(record, policy)
    trainer, params = make_trainer(case, ckpt.config_from_json(record["config"]))
    env = trainer.deployed_env  # the trained agents as deployed: behind the owners' alarm, if any
    state = ckpt.restore(policy, step, trainer.init(jax.random.key(0), params))
    return case, env, params, trainer, state, step


def policy_fn(trainer: Trainer, state: TrainState):
    def policy(obs: jax.Array, carry: jax.Array):
        action = trainer.policy_action(state.agents, state.stats, obs[None], jax.random.key(0), True)[0]
        return action, carry

    return policy, jnp.zeros(())


def rollouts(env, params, scenarios: AttackScenario, policy, carry) -> Trajectory:
    return jax.jit(jax.vmap(lambda s: run_episode(env, params, s, policy, carry)))(scenarios)


def summarize(env, params, scenarios, trajectory: Trajectory) -> dict:
    total = np.asarray(trajectory.reward).sum(axis=1)  # (cases, agents)
    global_total = total.sum(axis=1)
    before = np.asarray(trajectory.attacked) == 0
    action = np.abs(np.asarray(trajectory.action))
    return {
        "recovery_rate": float(recovered(env, params, trajectory, scenarios).mean()),
        "reward_global": {
            "mean": float(global_total.mean()),
            "std": float(global_total.std()),
            "median": float(np.median(global_total)),
            "p5": float(np.percentile(global_total, 5)),
        },
        "reward_per_agent_mean": {n: float(total[:, k].mean()) for k, n in enumerate(env.microgrid_names)},
        "mean_abs_action_before_attack": float(action[before].mean()) if before.any() else 0.0,
        "converged": bool(np.all(np.asarray(trajectory.converged))),
    }


def plot_histogram(controlled: np.ndarray, uncontrolled: np.ndarray, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    bins = np.linspace(min(controlled.min(), uncontrolled.min()), 0.0, 40)
    ax.hist(uncontrolled, bins=bins, alpha=0.6, label="no controller")
    ax.hist(controlled, bins=bins, alpha=0.6, label="trained agents")
    ax.set_xlabel("episode reward (sum over agents)")
    ax.set_ylabel("test cases")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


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
    ckpt.write_json(out / "summary.json", summary)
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
