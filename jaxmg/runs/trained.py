"""Restoring a trained policy from its run folder, the deterministic policy it deploys, and the message links it
is judged over (its messages' and its consensus base's)."""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from pathlib import Path

import jax

from jaxmg.env.environment import EnvParams, MicrogridEnv
from jaxmg.errors import DataError, UsageError
from jaxmg.grid.case import Case, load_case
from jaxmg.rl.messages import MessageChannel, base_over
from jaxmg.rl.trainer import Trainer, TrainState, make_trainer
from jaxmg.runs import checkpoint as ckpt


def load_trained(policy: Path) -> tuple[Case, MicrogridEnv, EnvParams, Trainer, TrainState, int]:
    """The case, environment, trainer and restored state of a training folder, read without writing to it
    (raises CheckpointError). The case comes from the folder the run recorded, so a user's own case works."""
    step, record = ckpt.latest_record(policy)
    case = ckpt.recorded_case(record, policy)
    trainer, params = make_trainer(case, ckpt.config_from_json(record["config"]))
    env = trainer.deployed_env  # the trained agents as deployed: behind the owners' alarm, if any
    state = ckpt.restore(policy, step, trainer.init(jax.random.key(0), params))
    return case, env, params, trainer, state, step


def message_channel(args: argparse.Namespace) -> MessageChannel | None:
    """The message links of a command's ``--message-loss`` and ``--message-late`` flags; None for healthy ones."""
    if args.message_loss > 0 or args.message_late > 0:
        return MessageChannel.of(args.message_loss, args.message_late)
    return None


def on_message_links(env: MicrogridEnv, channel: MessageChannel | None) -> MicrogridEnv:
    """``env`` with its owners' consensus base (if any) hearing its neighbours' corrections over ``channel``'s
    faults, as their messages travel (None: healthy links, ``env`` itself)."""
    base = env.config.consensus_base
    if base is None or channel is None:
        return env
    config = dataclasses.replace(env.config, consensus_base=base_over(base, channel))
    return dataclasses.replace(env, config=config)


def check_case_of_runs(given: str | None, policies: Sequence[Path], flag: str = "--case") -> None:
    """Refuse a case given explicitly (``flag``) beside ``policies`` runs unless it is the case each run was
    trained on (the same folder, read from the run's record): a run is always evaluated on its own case, so
    another one would be silently ignored. Raises a one-line :class:`UsageError`; reads, writes nothing."""
    if given is None or not policies:
        return
    try:
        case: Case | None = load_case(given)
    except DataError:
        case = None  # no case at all: certainly not a run's
    for policy in policies:
        own = ckpt.recorded_case(ckpt.latest_record(policy)[1], policy)
        if case is None or case.folder.resolve() != own.folder.resolve():
            where = f"{own.name} in {own.folder}" if case is not None and case.name == own.name else own.name
            raise UsageError(
                f"{flag} {given}: not the case of --policy {policy}, which was trained on {where}; "
                f"a run is evaluated on its own case: leave {flag} out"
            )


def policy_fn(trainer: Trainer, state: TrainState, channel: MessageChannel | None = None):
    """The deterministic policy of a trained state for :func:`jaxmg.env.rollout.run_episode`, and its first carry
    (:meth:`jaxmg.rl.trainer.Trainer.episode_policy`; ``channel``: the message links, None for healthy ones)."""
    return trainer.episode_policy(state.agents, state.stats, channel)
