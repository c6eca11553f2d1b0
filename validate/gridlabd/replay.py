"""Replay ``--cases`` test attacks of ``evaluate.policy`` (same distribution, seed and recovery rule) on
GridLAB-D twice, with every owner's policy federate and without a controller, and in JAX with the same policy.
Writes ``summary.json`` (recovery rates and rewards on both engines, per-case agreement, wall times),
``reward_histogram.png``, ``bus_voltages.png`` (GridLAB-D, the median controlled case, with and without the
agents) and ``jax_vs_gridlabd.png`` (the same case on both engines) in ``--out`` (default POLICY/gridlabd).
"""

from __future__ import annotations

import argparse

import numpy as np

from jaxmg import cli
from validate.cosim.scheduling import Job
from validate.gridlabd import pipeline

HELP = "the test attacks with and without the agents, beside JAX"
REPORT_FOLDER = "gridlabd"


def add_arguments(parser: cli.ArgumentParser) -> None:
    """The flags of this subcommand besides the shared ones (``--policy``, ``--cases``, the scheduling)."""
    parser.add_argument("--seed", type=int, help="test-case seed (default: the test distribution's own)")


def _episode_rewards(env, params, result: dict, row: dict) -> np.ndarray:
    """(T, agents) paper eq. (6) on a GridLAB-D episode, against its own pre-attack voltages."""
    import jax
    import jax.numpy as jnp

    from jaxmg.env.attacks import attack_started

    own = params.replace(v_steady=jnp.asarray(result["v_pre"], params.v_steady.dtype))
    voltage = jnp.asarray(result["interval_voltage"], own.v_steady.dtype)
    action = jnp.asarray(result["interval_correction"] / env.config.v_correction_scale_pu, own.v_steady.dtype)
    attacked = attack_started(pipeline.scenario(row), result["interval_time_s"], env.config.integration_step_s)
    return np.asarray(jax.vmap(env.reward, in_axes=(0, 0, 0, None))(voltage, action, attacked, own))


def _jobs(run: pipeline.TrainedRun, rows: list[dict], owners: pipeline.Owners) -> list[Job]:
    """Each test case twice: with the owners' policy federates (``_agents``) and without a controller (``_none``)."""
    steps = run.env.config.episode_steps
    jobs = []
    for k, row in enumerate(rows):
        controlled = pipeline.case_spec(run.case, run.env, row, steps, policy_digest=owners.digest)
        jobs.append(Job(f"case{k:03d}_agents", controlled, owners.paths))
        jobs.append(Job(f"case{k:03d}_none", pipeline.case_spec(run.case, run.env, row, steps)))
    return jobs


def _gridlabd_verdicts(run: pipeline.TrainedRun, results: dict, rows: list[dict]) -> tuple[dict, dict]:
    """Per mode (``agents``, ``none``): recovery, rewards and wall time on GridLAB-D, and the global rewards."""
    report, rewards = {}, {}
    for mode in ("agents", "none"):
        episodes = [results[f"case{k:03d}_{mode}"] for k in range(len(rows))]
        reward = np.stack([_episode_rewards(run.env, run.params, e, r) for e, r in zip(episodes, rows, strict=True)])
        rewards[mode] = reward.sum(axis=(1, 2))
        recovered = pipeline.recovered_on_gridlabd(episodes, rows, run.env, run.params)
        report[mode] = {
            "recovery_rate": float(recovered.mean()),
            "recovered": recovered.tolist(),
            "reward_global": {"mean": float(rewards[mode].mean()), "std": float(rewards[mode].std())},
            "wall_s_per_case": float(np.mean([float(e["wall_s"]) for e in episodes])),
        }
    return report, rewards


def _jax_verdicts(run: pipeline.TrainedRun, scenarios, controlled, uncontrolled) -> dict:
    """Recovery and mean global reward of the JAX rollouts with and without the agents."""
    from jaxmg.runs.evaluation import recovered

    def verdict(rollout) -> dict:
        return {
            "recovery_rate": float(recovered(run.env, run.params, rollout, scenarios).mean()),
            "reward_global_mean": float(np.asarray(rollout.reward).sum(axis=(1, 2)).mean()),
        }

    return {"controller": verdict(controlled), "no_controller": verdict(uncontrolled)}


def _plot(run: pipeline.TrainedRun, results: dict, rows: list[dict], rewards: dict, controlled, out) -> None:
    """The reward histogram, and the median controlled case on GridLAB-D with and without the agents and beside
    JAX."""
    from jaxmg import plots

    plots.plot_histogram(rewards["agents"], rewards["none"], out / "reward_histogram.png")
    median = int(np.argsort(rewards["agents"])[len(rows) // 2])
    agents, none = results[f"case{median:03d}_agents"], results[f"case{median:03d}_none"]
    plots.gfm_bus_voltages(
        run.env,
        run.params.replace(v_steady=agents["v_pre"]),
        [
            ("no controller", pipeline.GridLabDEpisode(none["interval_voltage"]), ":"),
            ("trained agents", pipeline.GridLabDEpisode(agents["interval_voltage"]), "-"),
        ],
        pipeline.first_start(rows[median]),
        run.gfm_bus_labels(),
        out / "bus_voltages.png",
        title=f"GridLAB-D, test case {median}",
    )
    title = f"test case {median} with the trained agents: JAX model vs GridLAB-D"
    pipeline.plot_engines(run, controlled, median, agents, rows[median], out / "jax_vs_gridlabd.png", title)


def run(args: argparse.Namespace) -> int:
    """The test cases on GridLAB-D with and without the agents and in JAX; the summary and the figures."""
    from jaxmg.env.controllers import no_control
    from jaxmg.outputs import write_json
    from jaxmg.runs.evaluation import rollouts

    trained = pipeline.load_run(args.policy)
    env, params = trained.env, trained.params
    out = cli.output_folder(args.out, "--out")
    owners = pipeline.export_policy_owners(trained, out / "owners")
    scenarios = env.config.test_attacks.sample(args.cases, seed=args.seed)
    rows = pipeline.scenario_rows(scenarios)
    controlled = rollouts(env, params, scenarios, *trained.policy())
    uncontrolled = rollouts(env, params, scenarios, *no_control(env))
    results, wall = pipeline.schedule(_jobs(trained, rows, owners), out / "cases", args, "GridLAB-D replay")
    report, rewards = _gridlabd_verdicts(trained, results, rows)
    summary = {
        "policy": str(args.policy),
        "checkpoint_iteration": trained.step,
        "cases": args.cases,
        "seed": env.config.test_attacks.seed if args.seed is None else args.seed,
        "scenarios": rows,
        "recovery_rule": pipeline.recovery_rule(float(params.band)),
        "gridlabd": {"controller": report["agents"], "no_controller": report["none"]},
        "jax": _jax_verdicts(trained, scenarios, controlled, uncontrolled),
        "jax_vs_gridlabd_controlled": [
            pipeline.voltage_gap(results[f"case{k:03d}_agents"]["interval_voltage"], controlled.voltage[k])
            for k in range(len(rows))
        ],
        **pipeline.provenance(args, wall),
    }
    write_json(out / "summary.json", summary)
    _plot(trained, results, rows, rewards, controlled, out)
    a, n, jax_rates = report["agents"], report["none"], summary["jax"]
    print(
        f"{args.cases} test cases on GridLAB-D: recovered {a['recovery_rate']:.0%} with the agents, "
        f"{n['recovery_rate']:.0%} without (JAX: {jax_rates['controller']['recovery_rate']:.0%} / "
        f"{jax_rates['no_controller']['recovery_rate']:.0%}); mean global reward {a['reward_global']['mean']:.3f} "
        f"vs {n['reward_global']['mean']:.3f}; {wall / 60:.1f} min"
    )
    print(f"wrote {out / 'summary.json'}, reward_histogram.png, bus_voltages.png, jax_vs_gridlabd.png")
    return 0
