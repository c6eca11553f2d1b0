"""One microgrid owner's controller in a replay: its own policy file in, its Vset correction out.

    python -m validate.cosim.policy_federate POLICY.npz --broker tcp://127.0.0.1:PORT --steps 40 --interval 0.1

The process loads exactly one owner policy (:mod:`validate.cosim.owner_policy`), subscribes to its own phase
voltages (``gridlabd/<MG>/voltage``, three per inverter that its policy file names) and publishes
``<MG>/v_correction`` (per unit) once per control interval; it never sees another owner's voltages or actor.
Its observation is V over the voltages it measured before the attack (the first interval's values; the owner's
own steady state), plus its previous action. Until its voltage alarm fires (the policy file's arming level,
:mod:`jaxmg.env.arming`, the environment's rule) it publishes no correction. An owner whose policy sends learned
messages also publishes ``<MG>/message`` (before the first interval about its steady state, then at
:data:`validate.cosim.protocol.MESSAGE_SLOT_S` into each interval about that interval's reading) and hears its
neighbours' ``<NB>/message`` of the interval before, by its policy's listening rule. Its messages' links fail as
the case spec says (``--message-late``, ``--message-loss`` from ``--fault-seed``: the draws of
:func:`validate.cosim.protocol.message_is_late` and :func:`~validate.cosim.protocol.message_is_lost`). An owner
whose policy has a consensus base controller under its increments publishes the correction it sent on
``<MG>/shared_correction`` (0 before the first interval, then at the same slot each interval) and reads its
base's neighbours' ``<NB>/shared_correction`` of the interval before; those links fail as its messages' do (a
late correction is the one of the interval before that, coupled at its base's late share since the owner
knows it came late; a lost one drops out of the interval's consensus term). A base with a readback gain also
reads ``gridlabd/<MG>/applied_correction``, the correction its GFM held over the interval before (per unit), and
integrates at that gain while it differs from the one it sent last.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from jaxmg import cli
from jaxmg.errors import RunError
from jaxmg.processes import ValueFederate
from validate.cosim.owner_policy import OwnerController, OwnerPolicy, load_owner
from validate.cosim.protocol import HANDSHAKE_S, HANDSHAKE_TRIES, MESSAGE_SLOT_S, message_is_late, message_is_lost


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    parser.add_argument("policy", type=Path, help="this owner's policy file (<MG>.npz)")
    parser.add_argument("--broker", required=True, help="HELICS broker address, e.g. tcp://127.0.0.1:23500")
    parser.add_argument("--steps", type=cli.positive_int, required=True, help="control intervals in the episode")
    parser.add_argument("--interval", type=cli.positive_float, required=True, help="control interval, s")
    parser.add_argument("--timeout", type=cli.positive_float, default=60.0, help="HELICS connection timeout, s")
    parser.add_argument("--fault-seed", type=int, default=0, help="the case's fault seed (default 0)")
    parser.add_argument(
        "--message-loss",
        type=cli.probability,
        default=0.0,
        help="probability that a message (a neighbour's correction) is lost (default 0)",
    )
    parser.add_argument(
        "--message-late",
        type=cli.probability,
        default=0.0,
        help="probability that this owner's message (correction) is one interval older (default 0)",
    )
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The flags; the policy file is read (and checked) by :func:`serve`."""
    return build_parser().parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: serve(parse_args(argv)))


def serve(args: argparse.Namespace) -> int:
    policy = load_owner(args.policy)  # a bad file: PolicyFileError, one line
    mg = policy.microgrid
    talks = isinstance(policy, OwnerPolicy) and policy.message_size > 0
    based = isinstance(policy, OwnerPolicy) and policy.has_base
    with ValueFederate(f"owner_{mg}", args.broker, args.timeout) as fed:
        voltage_in = fed.subscribe(f"gridlabd/{mg}/voltage")
        correction_out = fed.publish(f"{mg}/v_correction", "double")
        if talks:
            message_out = fed.publish(f"{mg}/message", "vector")
            heard_in = [fed.subscribe(f"{neighbour}/message") for neighbour in policy.neighbours]
        reads_back = based and policy.base_readback_gain > 0
        if reads_back:
            applied_in = fed.subscribe(f"gridlabd/{mg}/applied_correction")
        if based:
            shared_out = fed.publish(f"{mg}/shared_correction", "vector")
            shared_in = [fed.subscribe(f"{neighbour}/shared_correction") for neighbour in policy.base_neighbours]
        fed.enter()
        v_steady = None
        controller = OwnerController(policy, args.interval)
        noise_key = jax.random.key(policy.agent) if talks else None  # a private policy's message noise
        if talks:
            fed.send_vector(message_out, list(controller.outgoing(_age(args, policy.agent, 0), _draw(noise_key, -1))))
        shared = [0.0]  # the corrections it sent, newest first; none before the first interval
        if based:
            fed.send_vector(shared_out, [0.0])  # the environment's first step reads no correction sent
        for n in range(args.steps):
            for k in range(1, HANDSHAKE_TRIES + 1):  # the voltages may reach this process a step late
                fed.request_time(n * args.interval + k * HANDSHAKE_S)
                if fed.updated(voltage_in):
                    break
            else:
                raise RunError(f"{mg}: no voltages for the interval at {n * args.interval:.3f} s")
            voltage = np.asarray(fed.get_vector(voltage_in), np.float64)
            if voltage.shape != (policy.voltage_width,):
                raise RunError(
                    f"{mg}: gridlabd/{mg}/voltage carried {voltage.size} values, its policy observes "
                    f"{policy.voltage_width} (inverters {list(policy.inverters)})"
                )
            if v_steady is None:
                v_steady = voltage
            heard, corrections, late = None, [], []
            if talks:
                size = policy.message_size
                heard = controller.hear(_received(fed, heard_in, policy.neighbours, "message", size, policy, n, args))
            if based:
                sent = _received(fed, shared_in, policy.base_neighbours, "correction", 1, policy, n, args)
                corrections = [None if c is None else float(c[0]) for c in sent]
                late = [_age(args, j, n) == 2 for j in policy.base_neighbour_agents]  # each is stamped
            # its GFM held another correction than the one it sent last (0 before the first), as sent, per unit
            last_sent = controller.previous * policy.v_correction_scale_pu
            own_late = reads_back and _read_back(fed, applied_in, mg, n) != last_sent
            correction = controller.step(voltage / v_steady, heard, corrections, late, own_late)
            fed.send_double(correction_out, correction * policy.v_correction_scale_pu)
            shared = [correction, *shared][:2]
            if (talks or based) and n + 1 < args.steps:
                fed.request_time(n * args.interval + MESSAGE_SLOT_S)
                age = _age(args, policy.agent, n + 1)
                if talks:
                    fed.send_vector(message_out, list(controller.outgoing(age, _draw(noise_key, n))))
                if based:
                    fed.send_vector(shared_out, [shared[age - 1]])
    return 0


def _received(
    fed: ValueFederate,
    subscriptions: list,
    neighbours: Sequence[str],
    what: str,
    size: int,
    owner: OwnerPolicy,
    interval: int,
    args: argparse.Namespace,
) -> list[np.ndarray | None]:
    """The ``size`` values each of ``neighbours`` sent on its ``what`` topic for ``interval`` (in the interval
    before), as the owner receives them: None where its link lost one (:func:`message_is_lost`, the same draws
    for messages and corrections); one that never came is an error of the exchange, not a loss."""
    received: list[np.ndarray | None] = []
    for k, (subscription, neighbour) in enumerate(zip(subscriptions, neighbours, strict=True)):
        value = np.asarray(fed.get_vector(subscription), np.float64)
        if value.shape != (size,):
            raise RunError(f"no {what} of {size} values from {neighbour} for the interval at step {interval}")
        lost = message_is_lost(args.fault_seed, owner.agent, k, interval, args.message_loss)
        received.append(None if lost else value)
    return received


def _read_back(fed: ValueFederate, subscription, mg: str, interval: int) -> float:
    """The correction (per unit) that owner ``mg``'s GFM held over the interval before ``interval``, published
    with this interval's voltages; one that never came is an error of the exchange."""
    if not fed.updated(subscription):
        raise RunError(f"{mg}: no gridlabd/{mg}/applied_correction for the interval at step {interval}")
    return fed.get_double(subscription)


def _age(args: argparse.Namespace, agent: int, interval: int) -> int:
    """How old the reading is that owner ``agent``'s message heard in ``interval`` is about: 1, or 2 when late."""
    return 2 if message_is_late(args.fault_seed, agent, interval, args.message_late) else 1


def _draw(key, interval: int):
    return None if key is None else jax.random.fold_in(key, interval + 1)


if __name__ == "__main__":
    sys.exit(main())
