"""Gradients of a trajectory loss through the environment match central finite differences (float64)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.env.attacks import scenarios
from jaxmg.env.environment import make
from jaxmg.env.rollout import run_episode

STEPS = 12


@pytest.fixture(scope="module")
def env64(islanded_case):
    with jax.enable_x64(True):
        env, params = make(islanded_case, dtype=jnp.float64, solve_tol=1e-12)
    return dataclasses.replace(env, config=dataclasses.replace(env.config, episode_steps=STEPS)), params


def _loss_fn(env, params):
    def loss(dv, actions, m_q_scale):
        scenario = scenarios(gfm_index=[1], dv=[0.0], dp=[0.0], start_s=[0.3], duration_s=[100.0]).take(0)
        scenario = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64) if x.dtype == jnp.float32 else x, scenario)
        scenario = scenario.replace(dv=dv)
        model = params.model
        p = params.replace(model=model.replace(gfm=model.gfm.replace(m_q=model.gfm.m_q * m_q_scale)))

        def replay(obs, k):
            return actions[k], k + 1

        trajectory = run_episode(env, p, scenario, replay, jnp.int32(0))
        return jnp.sum((trajectory.voltage - p.v_steady) ** 2)

    return loss


@pytest.mark.slow
def test_trajectory_gradients_match_finite_differences(env64):
    env, params = env64
    with jax.enable_x64(True):
        loss = jax.jit(_loss_fn(env, params))
        dv = jnp.asarray(-0.04, jnp.float64)
        actions = 0.2 * jnp.cos(jnp.arange(STEPS * 3, dtype=jnp.float64)).reshape(STEPS, 3)
        scale = jnp.asarray(1.0, jnp.float64)
        g_dv, g_actions, g_scale = jax.jit(jax.grad(_loss_fn(env, params), argnums=(0, 1, 2)))(dv, actions, scale)
        eps = 1e-6
        fd_dv = (loss(dv + eps, actions, scale) - loss(dv - eps, actions, scale)) / (2 * eps)
        fd_scale = (loss(dv, actions, scale + eps) - loss(dv, actions, scale - eps)) / (2 * eps)
        direction = jax.random.normal(jax.random.key(0), actions.shape, jnp.float64)
        fd_actions = (loss(dv, actions + eps * direction, scale) - loss(dv, actions - eps * direction, scale)) / (
            2 * eps
        )
        pairs = {
            "attack magnitude": (float(g_dv), float(fd_dv)),
            "actions (directional)": (float(jnp.sum(g_actions * direction)), float(fd_actions)),
            "m_q": (float(g_scale), float(fd_scale)),
        }
    for name, (grad, fd) in pairs.items():
        print(f"d loss / d {name}: grad {grad:.8e}, finite difference {fd:.8e}")
        assert grad == pytest.approx(fd, rel=1e-3), name
        assert abs(grad) > 1e-8, f"{name}: a vanishing gradient proves nothing"


@pytest.mark.slow
def test_reward_gradient_at_zero_actions_is_finite_and_matches_central_differences(env64):
    """At zero actions every pre-attack deviation is 0: the norm in the reward must not turn that into NaN."""
    env, params = env64
    with jax.enable_x64(True):
        scenario = scenarios(gfm_index=[1], dv=[-0.04], dp=[0.0], start_s=[0.3], duration_s=[100.0]).take(0)
        scenario = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64) if x.dtype == jnp.float32 else x, scenario)

        def episode_return(actions):
            def replay(obs, k):
                return actions[k], k + 1

            return jnp.sum(run_episode(env, params, scenario, replay, jnp.int32(0)).reward)

        def first_reward(action):
            _, state = env.reset_to(scenario, params)
            return jnp.sum(env.step_env(state, action, params)[2])

        zeros = jnp.zeros((STEPS, env.n_agents), jnp.float64)
        grad = jax.jit(jax.grad(episode_return))(zeros)
        step_grad = jax.jit(jax.grad(first_reward))(zeros[0])
        loss = jax.jit(episode_return)
        eps = 1e-6
        basis = jnp.eye(zeros.size, dtype=jnp.float64).reshape(-1, *zeros.shape)
        fd = jnp.stack([(loss(eps * e) - loss(-eps * e)) / (2 * eps) for e in basis]).reshape(zeros.shape)
        grad, step_grad, fd = np.asarray(grad), np.asarray(step_grad), np.asarray(fd)
    assert np.all(np.isfinite(grad)) and np.all(np.isfinite(step_grad))
    # Before the attack the reward is -c |u|: its central difference at 0 is 0, and so is the env's derivative.
    np.testing.assert_array_equal(step_grad, 0.0)
    for k in (0, 2, 5, STEPS - 2):
        print(f"d return / d action[{k}]: grad {[f'{g:+.8e}' for g in grad[k].tolist()]}")
        print(f"              central difference {[f'{g:+.8e}' for g in fd[k].tolist()]}")
    assert np.max(np.abs(grad)) > 1e-3, "the attack makes the early actions matter"
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_gradients_through_a_closed_loop_wrt_searched_attack_sequences_match_finite_differences(env64):
    """The adversary's gradient: through the integral controller's loop, wrt the Vset and sensor sequences."""
    from jaxmg.env.attacks import AttackSequences
    from jaxmg.env.controllers import integral_controller

    env, params = env64
    with jax.enable_x64(True):
        scenario = scenarios(gfm_index=[1], dv=[0.0], dp=[0.0], start_s=[0.3], duration_s=[100.0]).take(0)
        scenario = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64) if x.dtype == jnp.float32 else x, scenario)
        controller = integral_controller(env, params, gain=0.8)
        zeros = AttackSequences.zeros(STEPS, params.model.n_gfm, env.n_agents, env.max_inverters_per_agent, jnp.float64)

        def loss(v_set, sensor):
            attacked = params.replace(attack_sequences=zeros.replace(v_set=v_set, sensor=sensor))
            trajectory = run_episode(env, attacked, scenario, *controller)
            return jnp.sum((trajectory.voltage - params.v_steady) ** 2)

        v_set = zeros.v_set.at[3:, 1].set(-0.03)
        sensor = zeros.sensor.at[3:].set(0.002)
        g_v, g_s = jax.jit(jax.grad(loss, argnums=(0, 1)))(v_set, sensor)
        value = jax.jit(loss)
        eps = 1e-6
        d_v = jax.random.normal(jax.random.key(1), v_set.shape, jnp.float64)
        d_s = jax.random.normal(jax.random.key(2), sensor.shape, jnp.float64)
        fd_v = (value(v_set + eps * d_v, sensor) - value(v_set - eps * d_v, sensor)) / (2 * eps)
        fd_s = (value(v_set, sensor + eps * d_s) - value(v_set, sensor - eps * d_s)) / (2 * eps)
        pairs = {
            "Vset sequence": (float(jnp.sum(g_v * d_v)), float(fd_v)),
            "sensor": (float(jnp.sum(g_s * d_s)), float(fd_s)),
        }
    for name, (grad, fd) in pairs.items():
        print(f"d loss / d {name} (directional): grad {grad:.8e}, finite difference {fd:.8e}")
        assert grad == pytest.approx(fd, rel=1e-4), name
        assert abs(grad) > 1e-8, f"{name}: a vanishing gradient proves nothing"
