"""Restoring a trained policy from its run folder, and the deterministic policy it deploys."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp

from jaxmg.env.environment import EnvParams, MicrogridEnv
from jaxmg.grid.case import Case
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


def policy_fn(trainer: Trainer, state: TrainState):
    def policy(obs: jax.Array, carry: jax.Array):
        action = trainer.policy_action(state.agents, state.stats, obs[None], jax.random.key(0), True)[0]
        return action, carry

    return policy, jnp.zeros(())
