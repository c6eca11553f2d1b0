"""Run one attack episode of the three-microgrid environment and report it.

    python -m jaxmg.env.simulate [--case CASE] --attack gfm=1,dv=-0.05,t=1.0 --plot episode.png
    python -m jaxmg.env.simulate --attack gfm=1,dv=-0.03,t=0.8 --attack gfm=4,dv=0.04,t=1.2,ramp=1.5

Prints, per control step, the time, each microgrid's lowest and highest phase voltage relative to its
pre-attack value, the per-agent rewards and the GFM frequencies; ``--plot`` draws the phase voltages of
the GFM buses (inverters 1, 4, 7) with the +-band. Without ``--attack`` one case of the test distribution
is drawn with ``--seed``. ``--controller integral`` applies the hand-written integral correction.

``--attack`` may be given once per attacked GFM (a coordinated attack), each with its own values: ``gfm`` (the
inverter number), ``dv`` (Vset offset, pu), ``t`` (its instant, s), and optionally ``dp`` (Pset offset, pu of
rating), ``duration`` (s; default to the episode's end), ``ramp`` (s over which the offset rises from 0; default
0, a step) and ``period`` (s, an on/off square wave; default 0, constant).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxmg import cli, plots
from jaxmg.env import controllers
from jaxmg.env.attacks import AttackScenario, per_gfm
from jaxmg.env.environment import EnvParams, MicrogridEnv, make
from jaxmg.env.rollout import Trajectory, run_episode
from jaxmg.errors import UsageError
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, load_case

ATTACK_FIELDS = {"gfm", "dv", "dp", "t", "duration", "ramp", "period"}
NON_NEGATIVE_FIELDS = {"t", "duration", "ramp", "period"}
UNTIL_THE_END_S = 1e6  # the default duration: past any episode's end


def attack_fields(text: str) -> tuple[int, dict[str, float]]:
    """``gfm=1,dv=-0.05,t=1.0[,dp=0,duration=2.0,ramp=0,period=0]`` -> the inverter number and the checked
    values, read without the case (duration: to the episode's end).

    Each value is checked as it is read, so a bad value is named even when other fields are missing.
    """
    fields: dict[str, str] = {}
    values: dict[str, float] = {"dp": 0.0, "duration": UNTIL_THE_END_S, "ramp": 0.0, "period": 0.0}
    for item in text.split(","):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in ATTACK_FIELDS:
            raise UsageError(f"--attack: '{item}' is not one of {sorted(ATTACK_FIELDS)} as key=value")
        fields[key] = value.strip()
        if key != "gfm":
            values[key] = _attack_number(key, fields[key])
    for required in ("gfm", "dv", "t"):
        if required not in fields:
            raise UsageError(f"--attack needs {required}=...")
    try:
        number = int(fields["gfm"])
    except ValueError:
        raise UsageError(f"--attack: gfm={fields['gfm']}: must be an inverter number") from None
    return number, values


def parse_attack(
    texts: str | Sequence[str], gfm_numbers: tuple[int, ...], episode_s: float = math.inf
) -> AttackScenario:
    """``--attack``'s texts (one per attacked GFM) -> one scenario of the case whose grid-forming inverters are
    ``gfm_numbers``. An attack that starts at or after the episode's end (``episode_s``, s) is refused: it
    would never act, and the episode would be reported as attacked all the same."""
    texts = [texts] if isinstance(texts, str) else list(texts)
    n = len(gfm_numbers)
    attacked = np.zeros(n, bool)
    fields = {key: np.zeros(n) for key in ("dv", "dp", "start_s", "duration_s", "ramp_s", "period_s")}
    for text in texts:
        number, values = attack_fields(text)
        if number not in gfm_numbers:
            raise UsageError(f"--attack: gfm={number} is not a grid-forming inverter; those are {list(gfm_numbers)}")
        if values["t"] >= episode_s:
            raise UsageError(
                f"--attack {text}: starts at or after the episode's end at {episode_s:g} s, so it would never act"
            )
        k = gfm_numbers.index(number)
        if attacked[k]:
            raise UsageError(f"--attack: gfm={number} is attacked twice; give each GFM one --attack")
        attacked[k] = True
        for key, name in (("dv", "dv"), ("dp", "dp"), ("start_s", "t"), ("duration_s", "duration")):
            fields[key][k] = values[name]
        fields["ramp_s"][k], fields["period_s"][k] = values["ramp"], values["period"]
    return per_gfm(attacked=attacked, **fields)


def _attack_number(key: str, text: str) -> float:
    # NaN would make every solve fail and the episode score a perfect 0; inf offsets or instants likewise.
    try:
        value = float(text)
    except ValueError:
        raise UsageError(f"--attack: {key}={text}: must be a number") from None
    if not math.isfinite(value):
        raise UsageError(f"--attack: {key}={text}: must be a finite number")
    if key in NON_NEGATIVE_FIELDS and value < 0:
        raise UsageError(f"--attack: {key}={text}: must not be negative")
    if key == "duration" and value == 0:
        raise UsageError(f"--attack: {key}={text}: must be positive (an attack of no duration never acts)")
    return value


def describe(scenario: AttackScenario, gfm_numbers: tuple[int, ...]) -> str:
    parts = []
    for k in np.flatnonzero(np.asarray(scenario.attacked)):
        end = float(scenario.end_s[k])
        until = "the end" if end >= UNTIL_THE_END_S else f"{end:.2f} s"
        shape = ""
        if float(scenario.ramp_s[k]) > 0:
            shape += f", ramp {float(scenario.ramp_s[k]):.2f} s"
        if float(scenario.period_s[k]) > 0:
            shape += f", on/off period {float(scenario.period_s[k]):.2f} s"
        parts.append(
            f"GFM {gfm_numbers[k]}: Vset {float(scenario.dv[k]):+.4f} pu,"
            f" Pset {float(scenario.dp[k]):+.4f} pu"
            f" from {float(scenario.start_s[k]):.2f} s to {until}{shape}"
        )
    return "; ".join(parts) if parts else "none"


def report(env: MicrogridEnv, params: EnvParams, trajectory: Trajectory, base_hz: float) -> str:
    ratio = np.asarray(trajectory.voltage / params.v_steady)
    real = env.inverter_mask
    reward = np.asarray(trajectory.reward)
    freq = np.asarray(trajectory.frequency)
    converged = np.asarray(trajectory.converged)
    names = env.microgrid_names
    header = ["step", "t [s]"] + [f"{n} V/Vss min..max" for n in names] + [f"r {n}" for n in names]
    header += ["f [Hz] GFMs"]
    lines = ["  ".join(header)]
    for k in range(ratio.shape[0]):
        t = (k + 1) * env.config.control_interval_s
        cells = [f"{k + 1:4d}", f"{t:5.2f}"]
        cells += [
            f"{ratio[k, a][real[a]].min():.4f}..{ratio[k, a][real[a]].max():.4f}".rjust(len(f"{n} V/Vss min..max"))
            for a, n in enumerate(names)
        ]
        # A failed step's reward is computed from the last valid voltages: a number that means nothing.
        cells += [
            (f"{reward[k, a]:+.4f}" if converged[k] else "failed").rjust(len(f"r {n}")) for a, n in enumerate(names)
        ]
        cells += [" ".join(f"{base_hz * f:.4f}" for f in freq[k])]
        lines.append("  ".join(cells))
    if not converged.all():
        lines.append(failure(env, converged))
        return "\n".join(lines)
    total = reward.sum(axis=0)
    lines.append(
        "episode return: "
        + ", ".join(f"{n} {r:+.3f}" for n, r in zip(names, total, strict=True))
        + f", global {total.sum():+.3f}"
    )
    return "\n".join(lines)


def failure(env: MicrogridEnv, converged: np.ndarray) -> str:
    """The verdict on an episode with a failed network solve: it failed, whatever its rewards add up to."""
    failed = np.flatnonzero(~converged)
    first_s = (failed[0] + 1) * env.config.control_interval_s
    return (
        f"episode failed: the network solve did not converge in {failed.size} of {converged.size} steps"
        f" (first at t = {first_s:.2f} s); it has no return"
    )


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    parser.add_argument("--case", default=DEFAULT_ISLANDED_CASE, help="an islanded case of network_data/")
    parser.add_argument(
        "--attack",
        action="append",
        help="gfm=N,dv=PU,t=S[,dp=PU,duration=S,ramp=S,period=S], once per attacked GFM; "
        "default: a test-distribution case",
    )
    parser.add_argument(
        "--seed", type=cli.non_negative_int, help="which test case to draw when --attack is not given (default 0)"
    )
    parser.add_argument("--controller", choices=["none", "integral"], default="none")
    parser.add_argument("--plot", type=Path, help="write the GFM-bus voltages to this PNG")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The flags, checked without the case and without writing anything (the attack's inverter is checked
    against the case once it is loaded)."""
    args = build_parser().parse_args(argv)
    for text in args.attack or ():
        attack_fields(text)
    if args.attack and args.seed is not None:
        raise UsageError(f"--seed {args.seed}: draws a test case, and --attack gives the attack: give one of the two")
    if args.plot is not None:
        cli.check_output_file(args.plot, "--plot")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: simulate(parse_args(argv)))


def simulate(args: argparse.Namespace) -> int:
    case = load_case(args.case)
    env, params = make(case)
    gfm_numbers = tuple(g.number for g in case.gfms)
    if args.attack:
        scenario = parse_attack(args.attack, gfm_numbers, env.config.episode_steps * env.config.control_interval_s)
    else:
        scenario = env.config.test_attacks.sample(1, seed=args.seed or 0).take(0)
    if args.plot:
        cli.writable_output_file(args.plot, "--plot")  # before the episode: a PNG it cannot write ends it now
    policy: controllers.Policy[Any]  # each controller keeps its own carry
    carry: Any
    if args.controller == "integral":
        policy, carry = controllers.integral_controller(env, params)
    else:
        policy, carry = controllers.no_control(env)
    trajectory = jax.jit(lambda s, c: run_episode(env, params, s, policy, c))(scenario, carry)
    title = f"{args.case}, attack {describe(scenario, gfm_numbers)}, controller {args.controller}"
    print(title)
    print(report(env, params, trajectory, case.base.frequency_hz))
    if args.plot:
        labels = [f"bus {gfm_numbers[g]} (node {case.gfms[g].node})" for g in env.agent_gfm_index]
        start = float(scenario.first_start_s)
        plots.gfm_bus_voltages(env, params, [("", trajectory, "-")], start, labels, args.plot, title)
        print(f"wrote {args.plot}")
    converged = np.asarray(trajectory.converged)
    if not converged.all():
        print(f"error: {failure(env, converged)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
