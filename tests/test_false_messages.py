"""A compromised owner's false messages (jaxmg.rl.false_messages, evaluate.false_messages): a forged message
reaches exactly the owners that listen to the liar, robust listening bounds what one liar among honest
neighbours can make an owner hear, and the search's verdicts are the exact recovery rule's on the honest
owners' buses of an independent rollout."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.env.recovery import recovered_mask
from jaxmg.env.rollout import run_episode
from jaxmg.grid.case import load_case
from jaxmg.rl.false_messages import false_message_search
from jaxmg.rl.messages import MessageChannel, graph_array, heard_median
from jaxmg.rl.trainer import PRESETS, TrainConfig, make_trainer


@pytest.fixture(scope="module")
def talking():
    """A small trainer whose owners send 3-entry messages and listen robustly, its params and initial state."""
    small = {**PRESETS["robust"], "n_envs": 4, "total_env_steps": 40, "buffer_size": 64, "message_size": 3}
    trainer, params = make_trainer(load_case("ieee123_3mg"), TrainConfig(**small, message_listening="median"))
    return trainer, params, trainer.init(jax.random.key(0), params)


def test_with_one_liar_beside_an_honest_neighbour_an_owner_hears_between_silence_and_the_honest_message():
    graph = graph_array(((0, 1, 1), (1, 0, 1), (1, 1, 0)))
    everyone = jnp.ones((3, 3), bool)
    keys = jax.random.split(jax.random.key(0), 200)
    for key in keys:
        messages = jax.random.uniform(key, (3, 4), minval=-1.0, maxval=1.0)  # owner 2 lies, whatever it says
        heard = np.asarray(heard_median(messages, graph, everyone))[0, :4]  # owner 0 hears 1 (honest) and 2
        honest = np.asarray(messages[1])
        assert np.all(np.minimum(0.0, honest) <= heard + 1e-7) and np.all(heard <= np.maximum(0.0, honest) + 1e-7)


def test_a_forged_message_reaches_exactly_the_owners_that_listen_to_the_liar(talking):
    trainer, _, state = talking
    graph = ((0, 1, 0), (0, 0, 0), (1, 0, 0))  # 0 hears 1, 2 hears 0
    trainer = dataclasses.replace(trainer, communication_graph=graph)
    obs = state.obs[:1]
    channel = MessageChannel.healthy()

    def heard(forged):
        return np.asarray(trainer.hear(state.agents.encoder, obs, jax.random.key(0), channel, forged))[0, :, -4:]

    truth, lie = heard(None), heard((1, jnp.asarray([0.9, -0.9, 0.9])))
    assert not np.allclose(truth[0], lie[0])  # owner 0 listens to the liar
    np.testing.assert_array_equal(truth[1:], lie[1:])  # owner 2 listens to owner 0 alone; owner 1 to nobody


@pytest.mark.slow
def test_the_search_judges_its_worst_lie_by_the_exact_rule_on_the_honest_owners_buses(talking):
    trainer, params, state = talking
    env = trainer.deployed_env
    case = env.config.test_attacks.sample(1, seed=7)
    scenario = jax.tree_util.tree_map(lambda leaf: leaf[0], case)
    liar = 2
    result = jax.jit(lambda s, k: false_message_search(trainer, state, env, params, s, liar, k, steps=2, restarts=2))(
        scenario, jax.random.key(0)
    )
    assert result.messages.shape == (env.config.episode_steps, 3)
    assert float(jnp.max(jnp.abs(result.messages))) <= 1.0

    def lying(obs, carry):  # the owners' policy with owner 2 sending the lie found, written out again
        key, step = carry
        key, draw = jax.random.split(key)
        forged = (liar, result.messages[step])
        return trainer.policy_action(state.agents, state.stats, obs[None], draw, True, None, forged)[0], (key, step + 1)

    trajectory = run_episode(env, params, scenario, lying, (jax.random.key(0), jnp.int32(0)))
    honest = np.asarray(trajectory.voltage)[None, :, :2] / np.asarray(params.v_steady)[:2]
    start = np.asarray(scenario.first_start_s)[None]
    expected = recovered_mask(honest, start, env.config.control_interval_s, float(params.band))[0]
    assert bool(result.recovered) == bool(expected and np.all(np.asarray(trajectory.converged)))


@pytest.mark.slow
@pytest.mark.long  # over the CI budget in the slow tier: before a release (the search itself stays in the slow tier)
def test_the_command_reports_the_honest_owners_recovery_and_refuses_a_policy_without_messages(tmp_path, capsys):
    from evaluate.false_messages import main as false_messages
    from train.fedsac import main as train

    tiny = ["--n-envs", "4", "--total-steps", "40", "--random-steps", "20", "--batch-size", "8", "--quiet"]
    assert train([*tiny, "--message-size", "2", "--out", str(tmp_path / "talk")]) == 0
    assert train([*tiny, "--out", str(tmp_path / "mute")]) == 0
    out = tmp_path / "lies"
    argv = ["--policy", str(tmp_path / "talk"), "--liar", "1", "--cases", "2", "--steps", "1", "--restarts", "1"]
    assert false_messages([*argv, "--out", str(out)]) == 0
    report = json.loads((out / "false_messages.json").read_text())
    figures = report["results"][str(tmp_path / "talk")]
    assert set(figures["per_liar_worst_recovery"]) == {"1"}
    # The search keeps the worst of what it visited, its starts included: never better than the random lies.
    assert figures["worst_recovery"] <= figures["random_recovery"] <= 1.0
    capsys.readouterr()
    assert false_messages(["--policy", str(tmp_path / "mute"), "--out", str(tmp_path / "x")]) == 2
    assert capsys.readouterr().err.startswith(f"error: --policy {tmp_path / 'mute'}: its owners send no messages")
