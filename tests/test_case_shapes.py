"""Shapes come from the case's agent-to-inverter map: a copied case whose microgrids hold 2, 4 and 3 inverters."""

from __future__ import annotations

import shutil

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.env.attacks import scenarios
from jaxmg.env.controllers import integral_controller
from jaxmg.env.environment import make
from jaxmg.env.rollout import run_episode
from jaxmg.errors import DataError
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, load_case, network_data_root

MOVED_GFL = ("3,1,gfl,57,350,280,80", "3,2,gfl,47,350,280,80")  # MG1's second GFL to node 47, in MG2


def _copy(tmp_path):
    root = tmp_path / "network_data"
    shutil.copytree(network_data_root(), root)
    return root / DEFAULT_ISLANDED_CASE


def _replace(path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))


@pytest.fixture(scope="module")
def uneven(tmp_path_factory):
    folder = _copy(tmp_path_factory.mktemp("uneven"))
    _replace(folder / "inverters.csv", *MOVED_GFL)
    return make(load_case(folder))


def test_uneven_microgrids_pad_to_the_largest_and_step_under_jit(uneven):
    env, params = uneven
    assert [len(m) for m in env.agent_inverters] == [2, 4, 3]
    assert env.agent_observed_phases == (6, 12, 9) and env.observed_phases_per_agent == 12
    assert env.observation_size == 13 and env.gfm_observation_slice == slice(0, 3)
    chex.assert_shape(params.v_steady, (3, 4, 3))
    obs, state = jax.jit(env.reset)(jax.random.key(0), params)
    chex.assert_shape(obs, (env.n_agents, env.observation_size))
    step = jax.jit(env.step)
    key = jax.random.key(1)
    for k in range(15):
        key, subkey = jax.random.split(key)
        obs, state, reward, terminated, _, info = step(subkey, state, jnp.full(env.n_agents, 0.1 * (k % 3)), params)
        chex.assert_shape(obs, (env.n_agents, env.observation_size))
        chex.assert_shape(reward, (env.n_agents,))
        chex.assert_shape(info["voltage"], (env.n_agents, 4, 3))
        assert bool(jnp.all(jnp.isfinite(obs))) and bool(jnp.all(jnp.isfinite(reward)))
        assert bool(info["converged"]) and not bool(terminated)
    mask = env.observation_mask
    assert mask.sum(axis=-1).tolist() == [7, 13, 10]
    # A padded slot reads its steady state exactly: V / V_ss = 1, so it never leaves the band nor costs reward.
    np.testing.assert_array_equal(np.asarray(obs)[~mask], 1.0)


def test_the_integral_controller_runs_on_uneven_microgrids(uneven):
    env, params = uneven
    policy, carry = integral_controller(env, params)
    for gfm in range(3):
        scenario = scenarios(gfm_index=[gfm], dv=[-0.05], dp=[0.0], start_s=[1.0], duration_s=[100.0]).take(0)
        trajectory = jax.jit(lambda s, c: run_episode(env, params, s, policy, c))(scenario, carry)
        assert bool(jnp.all(trajectory.converged))
        assert bool(jnp.all(jnp.isfinite(trajectory.reward))) and bool(jnp.all(jnp.isfinite(trajectory.obs)))
        # The controller acts on the attacked GFM's agent: its correction ends up pushing against the attack.
        agent = env.agent_gfm_index.index(gfm)
        assert float(trajectory.action[-1, agent]) > 0.3, (gfm, np.asarray(trajectory.action[-1]))


@pytest.mark.slow
def test_a_microgrid_without_its_own_gfm_is_refused(tmp_path):
    # MG2's GFM turned into a GFL, and no tie switches (so the network does not split the microgrids itself):
    # the agent of MG2 would have nothing to act on.
    folder = _copy(tmp_path)
    _replace(folder / "inverters.csv", "4,2,gfm,51,600,371,0", "4,2,gfl,51,600,371,0")
    gfm = folder / "gfm.csv"
    gfm.write_text("".join(line for line in gfm.read_text().splitlines(True) if not line.startswith("4,")))
    (folder / "gfl.csv").write_text((folder / "gfl.csv").read_text() + "4,0.02\n")
    _replace(folder / "case.toml", 'tie_switches = ["18-135", "60-160", "97-197"]', "tie_switches = []")
    _replace(folder / "environment.toml", "gfms = [1, 4, 7]", "gfms = [1, 7]")
    environment = folder / "environment.toml"
    environment.write_text(environment.read_text().replace("gfm = 4\n", "gfm = 1\n"))
    _replace(environment, "attacked_gfms = 3", "attacked_gfms = 2")  # a family cannot attack 3 of 2 GFMs
    with pytest.raises(DataError, match="needs exactly one GFM, has 0"):
        make(load_case(folder))
