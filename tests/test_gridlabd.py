"""GridLAB-D and HELICS: the GLM export loads and steps in the gridlabd wheel, agrees with the JAX model, a short
co-simulation closes the loop through the owners' policy federates, and no process outlives a case.

The ``cosim`` tests run the real wheels (gridlabd 6, helics 3) on loopback; each GridLAB-D step is ~20-35 ms of
wall time, so the simulated spans are kept to a few tenths of a second, except the Pset replay's (``slow``: its
P-f droop needs two whole seconds of GridLAB-D's clock).
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxmg.env.attacks import scenarios
from jaxmg.rl.normalization import RunningStats
from validate.cosim.orchestrator import CosimError, run_case
from validate.cosim.owner_policy import OwnerController, OwnerPolicy, PolicyFileError, export_owner_policies
from validate.cosim.protocol import CaseSpec, SpecError, message_is_late, message_is_lost
from validate.gridlabd.glm_export import export_glm
from validate.gridlabd.grid import GridLabDError, parse_complex, parse_real

AGENTS = [[0, 1, 2], [3, 4, 5], [6, 7, 8]]


def _spec(attack=None, **overrides) -> CaseSpec:
    """A spec of ``attack`` (an AttackScenario), or of a one-GFM step given by ``gfm_index``, ``dv``, ``dp``,
    ``start_s`` and ``duration_s`` overrides (default: -5 % on GFM 1 at 0.1 s)."""
    step = dict(gfm_index=0, dv=-0.05, dp=0.0, start_s=0.1, duration_s=5.0)
    step |= {key: overrides.pop(key) for key in list(overrides) if key in step}
    if attack is None:
        attack = scenarios(**{key: [value] for key, value in step.items()}).take(0)
    values = dict(
        case="ieee123_3mg",
        **CaseSpec.attack_fields(attack),
        episode_steps=3,
        control_interval_s=0.1,
        jax_step_s=0.02,
        warmup_s=0.1,
        trace_every_steps=10,
        agent_inverters=AGENTS,
    )
    return CaseSpec(**(values | overrides))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is dead for our purposes (its parent has not reaped it yet).
    status = Path(f"/proc/{pid}/status")
    return status.exists() and "\nState:\tZ" not in status.read_text()


def _pids(folder: Path) -> list[int]:
    return [int(line.split()[0]) for line in (folder / "pids.txt").read_text().splitlines()]


def _processes() -> list[tuple[int, str, int, int]]:
    """(pid, state, parent pid, process group) of every process, from /proc."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            pid, rest = stat.read_text().split(" (", 1)
        except OSError:
            continue
        fields = rest.rsplit(") ", 1)[1].split()
        found.append((int(pid), fields[0], int(fields[1]), int(fields[2])))
    return found


def _left_behind(pids: list[int]) -> list[int]:
    """Live processes among ``pids`` and in their process groups (each child leads a session of its own)."""
    return [pid for pid, state, _, group in _processes() if (pid in pids or group in pids) and state != "Z"]


def _owner_policies(folder: Path) -> list[Path]:
    rng = np.random.default_rng(0)
    paths = []
    for agent, name in enumerate(["MG1", "MG2", "MG3"]):
        policy = OwnerPolicy(
            microgrid=name,
            agent=agent,
            inverters=tuple(AGENTS[agent]),
            kernels=(rng.normal(size=(10, 8)) * 0.3, rng.normal(size=(8, 2)) * 0.3),
            biases=(np.zeros(8), np.zeros(2)),
            obs_mean=np.ones(10),
            obs_std=np.full(10, 0.01),
            v_correction_scale_pu=0.06,
            observe_previous_action=True,
        )
        path = folder / f"{name}.npz"
        policy.save(path)
        paths.append(path)
    return paths


# --- pieces without GridLAB-D ---


def test_gridlabd_value_strings_are_read_in_every_form():
    assert parse_complex("+2369.95-117.27j V") == pytest.approx(complex(2369.95, -117.27))
    assert parse_complex("+274.9656-0.0229d V") == pytest.approx(274.9656 * np.exp(-1j * np.deg2rad(0.0229)))
    assert parse_complex("+1+0.5r") == pytest.approx(np.exp(0.5j))
    assert parse_real("+60.0000000023 Hz") == pytest.approx(60.0000000023)
    with pytest.raises(GridLabDError, match=r"inv1\.freq.*'nan Hz'"):
        parse_real("nan Hz", "inv1.freq")


def test_the_export_refuses_a_case_it_cannot_represent(standard_case, islanded_case):
    with pytest.raises(ValueError, match="stiff source"):
        export_glm(standard_case, np.ones((0, 3)), stop_s=1.0)
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        export_glm(islanded_case, np.ones((2, 3)), stop_s=1.0)


def test_attacks_switch_on_at_the_jax_integration_step():
    # The environment applies an attack from the 20 ms step nearest its instant; GridLAB-D must too.
    assert _spec(start_s=0.505).attack_window()[0] == pytest.approx(0.5)
    assert _spec(start_s=0.515).attack_window()[0] == pytest.approx(0.52)


def test_a_case_spec_carries_the_whole_scenario_and_refuses_an_incomplete_file(tmp_path):
    spec = _spec(gfm_index=1, dv=0.0, dp=0.1)
    spec.write(tmp_path / "spec.json")
    assert CaseSpec.read(tmp_path / "spec.json") == spec
    assert spec.topic_widths() == [9, 9, 9]
    (tmp_path / "old.json").write_text((tmp_path / "spec.json").read_text().replace('"dp"', '"dq"'))
    with pytest.raises(SpecError, match=r"old\.json: field \['dp'\] is missing or unknown"):
        CaseSpec.read(tmp_path / "old.json")


def test_a_searched_attack_travels_in_the_spec_and_a_misshapen_one_is_refused(tmp_path):
    spec = _spec(v_set_sequence=[[0.0, -0.01, 0.0]] * 3, sensor_sequence=[[[0.001] * 9] * 3] * 3)
    spec.write(tmp_path / "spec.json")
    assert CaseSpec.read(tmp_path / "spec.json") == spec
    np.testing.assert_array_equal(spec.sequence("v_set_sequence", 3)[:, 1], -0.01)
    np.testing.assert_array_equal(spec.sequence("p_set_sequence", 3), np.zeros((3, 3)))  # empty: no attack
    assert spec.sequence("sensor_sequence", 27).shape == (3, 27)
    for bad in ([[0.0, -0.01, 0.0]] * 2, [[0.0, float("nan"), 0.0]] * 3, [[0.0], [0.0, 1.0], [0.0]]):
        with pytest.raises(SpecError, match=r"^spec field v_set_sequence: must be 3 finite rows of 3 values$"):
            dataclasses.replace(spec, v_set_sequence=bad).sequence("v_set_sequence", 3)


def test_worst_attacks_found_against_another_run_are_refused_in_one_line(tmp_path):
    import json

    from jaxmg.errors import UsageError
    from validate.gridlabd.attacks import read_attacks

    run = tmp_path / "run"
    path = tmp_path / "worst.json"
    for text, message in (
        ("{", r"not a worst-attack file of evaluate\.attack"),
        (json.dumps({"attacks": []}), r"field 'attacks' is missing or empty"),
        (json.dumps({"attacks": [{}], "policy": str(tmp_path / "other"), "checkpoint_iteration": 5}), r"another run"),
        (
            json.dumps({"attacks": [{}], "policy": str(run), "checkpoint_iteration": 4}),
            r"\(iteration 4\).*\(iteration 5\)",
        ),
    ):
        path.write_text(text)
        with pytest.raises(UsageError, match=rf"^--attacks {path}: .*{message}"):
            read_attacks(path, run, 5)
    assert read_attacks(path, run, 4)["checkpoint_iteration"] == 4


def test_an_owner_policy_whose_inverters_do_not_fit_its_actor_is_refused(tmp_path):
    path = _owner_policies(tmp_path)[0]
    policy = OwnerPolicy.load(path)
    dataclasses.replace(policy, inverters=(0, 1)).save(tmp_path / "short.npz")
    with pytest.raises(PolicyFileError, match=r"short\.npz: field 'inverters' = \[0, 1\] gives 7 observations"):
        OwnerPolicy.load(tmp_path / "short.npz")


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"base_late_share": float("nan")}, r"field 'base_late_share' = nan is not in \[0, 1\]"),
        ({"base_late_share": 1.5}, r"field 'base_late_share' = 1.5 is not in \[0, 1\]"),
        ({"base_neighbour_agents": (0, 2)}, r"field 'base_neighbour_agents' = \[0, 2\]$"),
        ({"base_neighbour_agents": (1,)}, r"field 'base_neighbour_agents' has 1 entries for 2 base_neighbours"),
        (
            {"base_neighbour_agents": (), "base_late_share": 1.0, "base_hold_lost": True},
            r"field 'base_hold_lost' needs 'base_neighbour_agents'$",
        ),
        ({"base_dead_band": -0.001}, r"field 'base_dead_band' = -0.001 is not in \[0, 1\)$"),
        (
            {"base_error_gain": 0.0, "base_coupling": 0.0, "base_dead_band": 0.006},
            r"field 'base_dead_band' needs a base \('base_error_gain' or 'base_coupling'\)$",
        ),
        ({"base_readback_gain": -0.1}, r"field 'base_readback_gain' = -0.1 is below 0$"),
        (
            {"base_error_gain": 0.0, "base_coupling": 0.0, "base_readback_gain": 0.5},
            r"field 'base_readback_gain' needs a base \('base_error_gain' or 'base_coupling'\)$",
        ),
    ],
)
def test_an_owner_policy_with_an_inconsistent_consensus_base_is_refused_naming_the_field(tmp_path, fields, message):
    base = {"base_error_gain": 0.8, "base_coupling": 0.3, "base_neighbours": ("MG2", "MG3")}
    base |= {"base_neighbour_agents": (1, 2), "base_weights": (1.0, 1.0), "base_late_share": 0.45}
    policy = dataclasses.replace(OwnerPolicy.load(_owner_policies(tmp_path)[0]), **base)
    policy.save(tmp_path / "based.npz")
    assert OwnerPolicy.load(tmp_path / "based.npz").base_late_share == 0.45  # carried as written
    dataclasses.replace(policy, base_hold_lost=True).save(tmp_path / "holding.npz")
    assert OwnerPolicy.load(tmp_path / "holding.npz").base_hold_lost
    dataclasses.replace(policy, base_dead_band=0.006).save(tmp_path / "banded.npz")
    assert OwnerPolicy.load(tmp_path / "banded.npz").base_dead_band == 0.006
    dataclasses.replace(policy, base_readback_gain=0.5).save(tmp_path / "reading_back.npz")
    assert OwnerPolicy.load(tmp_path / "reading_back.npz").base_readback_gain == 0.5
    dataclasses.replace(policy, **fields).save(tmp_path / "bad.npz")
    with pytest.raises(PolicyFileError, match=r"bad\.npz: " + message):
        OwnerPolicy.load(tmp_path / "bad.npz")


def test_a_smaller_microgrids_owner_pads_its_readings_as_the_environment_does(tmp_path):
    from validate.cosim.owner_policy import observation
    from validate.gridlabd.federate import agent_voltages

    policy = dataclasses.replace(OwnerPolicy.load(_owner_policies(tmp_path)[1]), inverters=(3, 4), padded_inverters=3)
    policy.save(tmp_path / "small.npz")
    assert OwnerPolicy.load(tmp_path / "small.npz").reading_width == 9
    reading = np.array([[0.99, 0.98, 0.97], [1.01, 1.02, 1.03]])
    obs = observation(reading, 0.25, policy)
    np.testing.assert_array_equal(obs, [*reading.reshape(-1), 1.0, 1.0, 1.0, 0.25])
    terminal = np.arange(15.0).reshape(5, 3)
    laid_out = agent_voltages(terminal, [[0, 1, 2], [3, 4]])
    np.testing.assert_array_equal(laid_out[1], [terminal[3], terminal[4], [1.0, 1.0, 1.0]])
    np.testing.assert_array_equal(laid_out[0], terminal[:3])


@pytest.mark.slow
def test_owner_policy_files_act_exactly_as_the_trained_agents(tmp_path, env_and_params):
    from jaxmg.rl.trainer import TrainConfig, Trainer

    env, params = env_and_params
    trainer = Trainer(env, TrainConfig(n_envs=2, total_env_steps=2, buffer_size=16))
    state = trainer.init(jax.random.key(3), params)
    rng = np.random.default_rng(1)
    stats = RunningStats(
        count=jax.numpy.asarray(50.0),
        mean=jax.numpy.asarray(1.0 + 0.01 * rng.normal(size=(3, 10)), jax.numpy.float32),
        m2=jax.numpy.asarray(50.0 * (0.02 + 0.01 * rng.random(size=(3, 10))) ** 2, jax.numpy.float32),
    )
    state = state.replace(stats=stats)
    paths = export_owner_policies(env, trainer, state, tmp_path)
    assert [p.name for p in paths] == ["MG1.npz", "MG2.npz", "MG3.npz"]
    obs = (1.0 + 0.03 * rng.normal(size=(5, 3, 10))).astype(np.float32)
    expected = np.asarray(
        trainer.policy_action(state.agents, state.stats, jax.numpy.asarray(obs), jax.random.key(0), True)
    )
    owners = [OwnerPolicy.load(p) for p in paths]
    actual = np.array([[owners[a].action(obs[k, a]) for a in range(3)] for k in range(5)])
    np.testing.assert_allclose(actual, expected, atol=2e-5)
    (tmp_path / "bad.npz").write_bytes(b"not a policy")
    with pytest.raises(PolicyFileError, match=r"bad\.npz: not an owner policy file"):
        OwnerPolicy.load(tmp_path / "bad.npz")
    np.savez(tmp_path / "other.npz", format="something-else")
    with pytest.raises(PolicyFileError, match=r"other\.npz: field 'format'"):
        OwnerPolicy.load(tmp_path / "other.npz")


# --- GridLAB-D ---


@pytest.mark.cosim
def test_the_glm_loads_steps_and_starts_at_the_jax_steady_state(tmp_path, islanded_case):
    from validate.gridlabd.jax_reference import gfm_terminal_phasors

    # DirectGridLabD holds one model per process: GridLAB-D runs in a process of its own, as in a replay.
    script = f"""
import numpy as np
from jaxmg.grid.case import load_case
from validate.gridlabd.grid import GridLabDGrid
from validate.gridlabd.jax_reference import gfm_terminal_phasors
case = load_case("ieee123_3mg")
grid = GridLabDGrid(case, gfm_terminal_phasors(case), {str(tmp_path)!r}, duration_s=1.0)
grid.step(6)
obs = grid.observe()
np.savez({str(tmp_path / "obs.npz")!r}, v=obs.terminal_voltage, f=obs.gfm_frequency)
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    glm = (tmp_path / "ieee123_3mg.glm").read_text()
    assert glm.count("object inverter_dyn") == 9
    assert glm.count("GRID_FORMING") == 3 and glm.count("GFL_CURRENT_SOURCE") == 6
    obs = np.load(tmp_path / "obs.npz")
    assert obs["v"].shape == (9, 3) and np.all(np.isfinite(obs["v"]))
    assert np.all(np.abs(obs["f"] - 1.0) < 1e-3)
    # Started from the JAX operating point, GridLAB-D stays within 0.5 % of it at every GFM terminal phase.
    assert np.abs(obs["v"][[0, 3, 6]] - np.abs(gfm_terminal_phasors(islanded_case))).max() < 5e-3


@pytest.mark.slow
@pytest.mark.cosim
# Both drivings in the long tier, to keep the CI script in budget.
@pytest.mark.long
@pytest.mark.parametrize("time_accurate", [True, False], ids=["per-step", "gridlabd-deltamode"])
def test_gridlabds_gfm_regulates_a_reading_that_moves_less_than_its_bus(tmp_path, islanded_case, time_accurate):
    """After a +1 % Vset step at GFM 1, every GFM's own voltage reading (``pCircuit_V_Avg_pu``, the mean phase
    magnitude its voltage loop regulates) moves 0.75-0.85 of the mean magnitude of the node it is attached to,
    while that node's voltage is its EMF less the filter drop of its current: the reading, not the network,
    differs. The calibrated case's ``v_sensor_gain`` models this (docs/gridlabd.md). It does so in the replays'
    per-step driving and in GridLAB-D's own deltamode alike. In the per-step driving GFM 1 alone takes up the
    load change, which no droop constant reproduces."""
    script = f"""
import math
import numpy as np
from jaxmg.grid.case import load_case
from validate.gridlabd.glm_format import inverter_name, node_name
from validate.gridlabd.grid import GridLabDGrid, parse_complex, parse_real
from validate.gridlabd.jax_reference import gfm_terminal_phasors
case = load_case("ieee123_3mg")
grid = GridLabDGrid(case, gfm_terminal_phasors(case), {str(tmp_path)!r}, duration_s=1.2, time_accurate={time_accurate})
grid.start(0.3)
def read():
    node, reading, filter_gap, p_node, p_reading = [], [], [], [], []
    for g in case.gfms:
        name = inverter_name(g.number)
        v = [parse_complex(grid.get(node_name(g.node), f"voltage_{{p}}")) for p in "ABC"]
        i = [parse_complex(grid.get(name, f"phase{{p}}_I_Out")) for p in "ABC"]
        node.append(np.mean([abs(x) for x in v]) * math.sqrt(3) / (case.base.kv_ll * 1000))
        reading.append(parse_real(grid.get(name, "pCircuit_V_Avg_pu")))
        z = complex(g.gfm.r_filter_pu, g.gfm.x_filter_pu) * (case.base.kv_ll * 1000) ** 2 / (g.rating_kva * 1000)
        e = parse_complex(grid.get(name, "e_droop_A"))
        filter_gap.append(abs(abs(e - z * i[0]) - abs(v[0])) * math.sqrt(3) / (case.base.kv_ll * 1000))
        p_node.append(sum((a * b.conjugate()).real for a, b in zip(v, i)) / (g.rating_kva * 1000))
        p_reading.append(parse_real(grid.get(name, "p_measure")))
    return node, reading, filter_gap, p_node, p_reading
before = read()
grid.set_v_set(0, case.gfms[0].gfm.v_set_pu + 0.01)
grid.step(450)
after = read()
np.savez({str(tmp_path / "read.npz")!r}, before=np.array(before), after=np.array(after))
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    read = np.load(tmp_path / "read.npz")
    (node0, reading0, _, p_node0, p_reading0), (node1, reading1, filter_gap, p_node1, p_reading1) = (
        read["before"],
        read["after"],
    )
    assert np.all(node1 - node0 > 3e-3)  # the step raised every GFM bus
    ratio = (reading1 - reading0) / (node1 - node0)
    dp_node, dp_reading = p_node1 - p_node0, p_reading1 - p_reading0
    print(f"reading over node voltage change {ratio}; P change from the node {dp_node}, from the reading {dp_reading}")
    assert np.all((ratio > 0.75) & (ratio < 0.9)), ratio
    assert np.all(filter_gap < 1e-4), filter_gap  # the node's voltage is the EMF less the filter drop
    if time_accurate:
        # Between whole seconds the stepped GFM carries the load change its voltage causes (its angles take the
        # droop's drift only at those steps), by its node's P and its reading alike.
        assert dp_node[0] > 5 * np.abs(dp_node[1:]).max() and np.abs(dp_node - dp_reading).max() < 2e-3


@pytest.mark.slow
@pytest.mark.cosim
@pytest.mark.parametrize("vertical_embedding", [0, pytest.param(4, marks=[pytest.mark.slow, pytest.mark.long])])
def test_robust_owner_policies_integrate_and_hide_the_correction_as_the_trained_agents(
    tmp_path, islanded_case, vertical_embedding
):
    """The robust preset's policy (incremental actions, an actor that does not see its correction, three readings
    per observation, band-scaled observations; with and without a vertical critic, whose combination the actor
    never reads) exported to owner files and run as the federates run them, from their own readings: the same
    corrections as the environment's, step by step through an attack."""
    from jaxmg.rl.trainer import PRESETS, TrainConfig, make_trainer
    from validate.cosim.owner_policy import observation

    small = {**PRESETS["robust"], "n_envs": 2, "total_env_steps": 2, "buffer_size": 16}
    config = TrainConfig(**small, vertical_embedding=vertical_embedding)
    trainer, params = make_trainer(islanded_case, config)
    env = trainer.deployed_env  # behind the owners' voltage alarm, as the replay deploys it
    state = trainer.init(jax.random.key(4), params)
    owners = [OwnerPolicy.load(p) for p in export_owner_policies(env, trainer, state, tmp_path)]
    assert all(o.action_increment == env.config.action_increment and o.observation_history == 3 for o in owners)
    assert all(o.arming_level == env.config.arming_level > 0 for o in owners)
    controllers = [OwnerController(o, env.config.control_interval_s) for o in owners]
    obs, env_state = env.reset_to(params.scenarios.take(0), params)
    width = env.observed_phases_per_agent
    alarms = []
    for _ in range(15):
        reading = np.asarray(obs[:, :width], np.float64)
        ours = [c.step(reading[k]) for k, c in enumerate(controllers)]
        action = trainer.policy_action(state.agents, state.stats, obs[None], jax.random.key(0), True)[0]
        obs, env_state, *_, info = env.step_env(env_state, action, params)
        theirs = np.asarray(info["applied_correction"]) / float(params.v_correction_scale)
        np.testing.assert_allclose(ours, theirs, atol=2e-5)
        alarms.append(np.asarray(info["armed"]))
    assert not alarms[0].any() and alarms[-1].any()  # silent until the attack, as in the environment
    # The actor cannot see its correction: another previous correction changes nothing of the action.
    x = observation(reading[0], 0.3, owners[0], controllers[0].past)
    assert owners[0].action(x) == owners[0].action(np.concatenate([x[:-1], [-0.6]]))


@pytest.mark.slow
def test_a_short_cosimulation_closes_the_loop_through_every_owner(tmp_path):
    owners = _owner_policies(tmp_path)
    progress = []
    result = run_case(_spec(), tmp_path / "case.npz", owner_policies=owners, timeout_s=400, on_progress=progress.append)
    assert progress == pytest.approx([0.1, 0.2, 0.3])
    voltage, correction = result["interval_voltage"], result["interval_correction"]
    assert voltage.shape == (3, 3, 3, 3) and correction.shape == (3, 3)
    # What each owner sent is its own policy's answer to the voltages it was shown (its 9, over its own
    # pre-attack values), so the exchange carried the right data to the right federate at the right time.
    shown = np.concatenate([result["v_pre"][None], voltage[:-1]])
    for a, path in enumerate(owners):
        policy = OwnerPolicy.load(path)
        previous = 0.0
        for n in range(3):
            action = policy.action(np.concatenate([(shown[n, a] / result["v_pre"][a]).ravel(), [previous]]))
            assert correction[n, a] == pytest.approx(action * 0.06, abs=1e-9)
            previous = action
    # The attack (GFM 1, -5 % at 0.1 s) moved its bus.
    assert voltage[-1, 0, 0].mean() < result["v_pre"][0, 0].mean() - 0.005
    time.sleep(0.5)
    assert not [pid for pid in _pids(tmp_path / "case") if _alive(pid)]


@pytest.mark.slow
@pytest.mark.cosim
def test_a_searched_vset_sequence_acts_on_gridlabd_as_the_same_step_by_the_rule(tmp_path):
    # -5 % on GFM 1 from 0.1 s: once by the scenario's rule, once as a searched sequence on a zero offset.
    by_rule = run_case(_spec(), tmp_path / "rule.npz", timeout_s=400)
    sequence = [[0.0, 0.0, 0.0], [-0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]]
    searched = run_case(_spec(dv=0.0, v_set_sequence=sequence), tmp_path / "searched.npz", timeout_s=400)
    np.testing.assert_allclose(searched["trace_voltage"], by_rule["trace_voltage"], rtol=0, atol=1e-9)
    assert by_rule["interval_voltage"][-1, 0, 0].mean() < by_rule["v_pre"][0, 0].mean() - 0.005


@pytest.mark.slow
@pytest.mark.cosim
def test_searched_false_data_reach_each_owner_on_its_own_reading(tmp_path):
    owners = _owner_policies(tmp_path)
    fake = np.random.default_rng(1).uniform(-0.002, 0.002, (3, 27))  # per interval: 9 readings of 3 owners
    spec = _spec(sensor_sequence=fake.tolist())
    result = run_case(spec, tmp_path / "case.npz", owner_policies=owners, timeout_s=400)
    voltage, correction = result["interval_voltage"], result["interval_correction"]
    shown = np.concatenate([result["v_pre"][None], voltage[:-1]])
    for a, path in enumerate(owners):
        policy = OwnerPolicy.load(path)
        previous = 0.0
        for n in range(3):
            # The reading at the end of interval n - 1 carries that interval's false data, over V / V_ss.
            reading = (shown[n, a] / result["v_pre"][a]).ravel() + (fake[n - 1, 9 * a : 9 * (a + 1)] if n else 0.0)
            action = policy.action(np.concatenate([reading, [previous]]))
            assert correction[n, a] == pytest.approx(action * 0.06, abs=1e-9)
            previous = action


def test_a_brokers_port_is_free_with_the_block_after_it_and_below_the_ephemeral_range(monkeypatch, tmp_path):
    import socket

    from jaxmg import processes

    port = processes.free_port()
    ephemeral_low = int(processes._EPHEMERAL_RANGE.read_text().split()[0])
    assert port >= processes._LOWEST_PORT and port + processes.PORT_BLOCK <= ephemeral_low
    held = socket.socket()
    held.bind(("127.0.0.1", port + 5))  # a port of the block in use: that block is never returned
    try:
        for _ in range(20):
            start = processes.free_port()
            assert not start <= port + 5 < start + processes.PORT_BLOCK
    finally:
        held.close()
    # With no room below the ephemeral range, a port the kernel picks.
    (tmp_path / "range").write_text("10010 60999\n")
    monkeypatch.setattr(processes, "_EPHEMERAL_RANGE", tmp_path / "range")
    assert processes.free_port() >= 1024


@pytest.mark.cosim
def test_a_case_past_its_time_limit_leaves_no_process(tmp_path):
    owners = _owner_policies(tmp_path)
    with pytest.raises(CosimError, match="limit"):
        run_case(_spec(episode_steps=40), tmp_path / "slow.npz", owner_policies=owners, timeout_s=8)
    pids = _pids(tmp_path / "slow")
    assert len(pids) == 5  # broker, GridLAB-D, three owners
    time.sleep(0.5)
    assert not [pid for pid in pids if _alive(pid)]
    assert not (tmp_path / "slow.npz").exists()


@pytest.mark.cosim
def test_ctrl_c_leaves_no_process(tmp_path):
    owners = _owner_policies(tmp_path)
    _spec(episode_steps=40).write(tmp_path / "spec.json")
    # A shell that starts jobs in the background (nohup, CI runners) hands them SIGINT ignored; an interactive
    # terminal does not. The orchestrator here gets the terminal's default, as a user's Ctrl-C would find it.
    script = f"""
import signal
signal.signal(signal.SIGINT, signal.default_int_handler)
from pathlib import Path
from validate.cosim.orchestrator import run_case
from validate.cosim.protocol import CaseSpec
run_case(CaseSpec.read(Path({str(tmp_path / "spec.json")!r})), Path({str(tmp_path / "int.npz")!r}),
         owner_policies=[Path(p) for p in {[str(p) for p in owners]!r}], timeout_s=300)
"""
    orchestrator = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.PIPE, text=True)
    pids_file = tmp_path / "int" / "pids.txt"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not pids_file.exists() or len(pids_file.read_text().splitlines()) < 5):
        time.sleep(0.2)
    time.sleep(2.0)  # the federates are connecting or stepping
    orchestrator.send_signal(signal.SIGINT)
    try:
        _, stderr = orchestrator.communicate(timeout=60)
    finally:
        if orchestrator.poll() is None:
            orchestrator.kill()
    assert "KeyboardInterrupt" in stderr
    pids = _pids(tmp_path / "int")
    assert len(pids) == 5
    time.sleep(0.5)
    assert not [pid for pid in pids if _alive(pid)]


@pytest.mark.cosim
@pytest.mark.parametrize("signum", [signal.SIGKILL, signal.SIGHUP], ids=["SIGKILL", "SIGHUP"])
def test_killing_the_orchestrator_mid_case_leaves_no_process(tmp_path, signum):
    owners = _owner_policies(tmp_path)
    _spec(episode_steps=40).write(tmp_path / "spec.json")
    # The script installs what the CLI (python -m validate.gridlabd) installs.
    script = f"""
from pathlib import Path
from jaxmg.processes import interrupt_on_termination
from validate.cosim.orchestrator import run_case
from validate.cosim.protocol import CaseSpec
interrupt_on_termination()
run_case(CaseSpec.read(Path({str(tmp_path / "spec.json")!r})), Path({str(tmp_path / "kill.npz")!r}),
         owner_policies=[Path(p) for p in {[str(p) for p in owners]!r}], timeout_s=300)
"""
    orchestrator = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.PIPE, text=True)
    pids_file = tmp_path / "kill" / "pids.txt"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not pids_file.exists() or len(pids_file.read_text().splitlines()) < 5):
        time.sleep(0.2)
    time.sleep(3.0)  # the federates are connecting or stepping
    orchestrator.send_signal(signum)
    try:
        _, stderr = orchestrator.communicate(timeout=60)
    finally:
        if orchestrator.poll() is None:
            orchestrator.kill()
    if signum == signal.SIGHUP:  # handled like a Ctrl-C, not the default death
        assert "Terminated: SIGHUP" in stderr, stderr[-2000:]
    pids = _pids(tmp_path / "kill")
    assert len(pids) == 5  # broker, GridLAB-D, three owners
    deadline = time.monotonic() + 5.0
    while _left_behind(pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _left_behind(pids)


@pytest.mark.cosim
@pytest.mark.slow
@pytest.mark.long  # out of CI's slow tier for its budget; the searched Vset sequence's replay covers the attack path
def test_a_pset_attack_replayed_on_gridlabd_moves_the_gfm_powers_as_in_jax(tmp_path, env_and_params):
    from validate.gridlabd.jax_reference import set_point_schedule, trace

    _, params = env_and_params
    model = params.model
    attack = dict(gfm_index=1, dv=0.0, dp=0.1, start_s=0.1, duration_s=5.0)  # +0.1 pu on GFM 4's Pset, no control
    # GridLAB-D's P-f droop moves only at whole seconds of its clock (validate/README.md): the 1 s warm-up
    # crosses one, to settle before the attack, and the episode the next, 0.99 s in.
    result = run_case(_spec(**attack, episode_steps=11, warmup_s=1.0), tmp_path / "pset.npz", timeout_s=900)
    jax_trace = trace(model, set_point_schedule(model, 55, scenarios(**{k: [v] for k, v in attack.items()}).take(0)))
    jax_pre, jax_settled = np.asarray(model.steady_outputs.p, np.float64), jax_trace.gfm_p[-1]
    gld_pre, gld_settled = result["interval_p"][0], result["interval_p"][-1]
    np.set_printoptions(precision=4, suppress=True)
    print(f"\nGFM P change, pu of rating (GFM 1, 4, 7): JAX {jax_settled - jax_pre}, GridLAB-D {gld_settled - gld_pre}")
    print(f"settled GFM P: JAX {jax_settled}, GridLAB-D {gld_settled}")
    assert jax_settled[1] - jax_pre[1] > 0.05 and gld_settled[1] - gld_pre[1] > 0.05  # the attack reached both
    # Within the fidelity report's settled bounds (P within 0.7 % of rating there): 1 % of rating.
    np.testing.assert_allclose(gld_settled, jax_settled, atol=0.01)
    np.testing.assert_allclose(gld_settled - gld_pre, jax_settled - jax_pre, atol=0.01)


@pytest.mark.cosim
@pytest.mark.slow
@pytest.mark.long  # to keep CI in budget; the searched Vset sequence's replay covers the attack path in the slow tier
def test_a_coordinated_attack_with_a_ramp_replayed_on_gridlabd_settles_as_in_jax(tmp_path, env_and_params):
    from jaxmg.env.attacks import per_gfm
    from validate.gridlabd.jax_reference import set_point_schedule, trace

    _, params = env_and_params
    model = params.model

    def attack(ramp_s: float):
        # GFM 1: a -3 % Vset step at 0.1 s; GFM 4: -4 % reached over a ramp from 0.2 s; GFM 7 untouched.
        return per_gfm(
            attacked=[True, True, False],
            dv=[-0.03, -0.04, 0.0],
            dp=[0.0, 0.0, 0.0],
            start_s=[0.1, 0.2, 0.0],
            duration_s=[5.0, 5.0, 0.0],
            ramp_s=[0.0, ramp_s, 0.0],
        )

    # No control; the 1 s warm-up settles GridLAB-D before the attack, as in the Pset replay.
    result = run_case(_spec(attack(0.4), episode_steps=11, warmup_s=1.0), tmp_path / "coord.npz", timeout_s=900)
    per_interval = round(0.1 / model.info.dt)
    jax_pre = np.asarray(model.steady_outputs.terminal_voltage, np.float64)[AGENTS]

    def interval_voltage(scenario):
        jax_trace = trace(model, set_point_schedule(model, 55, scenario))
        return jax_trace, jax_trace.terminal_voltage[per_interval - 1 :: per_interval][:, AGENTS]  # (11, 3, 3, 3)

    jax_trace, jax_v = interval_voltage(attack(0.4))
    _, step_v = interval_voltage(attack(0.0))  # the same attack with GFM 4's offset as a step instead
    gld_v, gld_pre = result["interval_voltage"], result["v_pre"]

    def gfm_bus(v, pre):  # (T, 3): each GFM bus's mean phase-voltage change
        return (v - pre)[:, :, 0].mean(-1)

    jax_change, gld_change, step_change = gfm_bus(jax_v, jax_pre), gfm_bus(gld_v, gld_pre), gfm_bus(step_v, jax_pre)
    gap_v = np.abs(gld_v[-1] - jax_v[-1])
    gap_p = np.abs(result["interval_p"][-1] - jax_trace.gfm_p[-1])
    gap_q = np.abs(result["interval_q"][-1] - jax_trace.gfm_q[-1])
    np.set_printoptions(precision=4, suppress=True)
    print(f"\nsettled GFM-bus |V| change (GFM 1, 4, 7): JAX {jax_change[-1]}, GridLAB-D {gld_change[-1]}")
    print(
        f"0.4 s, half-way up the ramp, GFM 4 bus: JAX {jax_change[3, 1]:.4f} (as a step {step_change[3, 1]:.4f}), "
        f"GridLAB-D {gld_change[3, 1]:.4f}"
    )
    print(
        f"settled max |dV| over the 27 observed phases {gap_v.max():.2e} pu; GFM P JAX {jax_trace.gfm_p[-1]}, "
        f"GridLAB-D {result['interval_p'][-1]} (max gap {gap_p.max():.2e}); Q max gap {gap_q.max():.2e}"
    )
    # Both engines saw both attacks: the attacked GFMs' buses settle 1.5 % or more below their pre-attack value.
    assert np.all(jax_change[-1, :2] < -0.015) and np.all(gld_change[-1, :2] < -0.015)
    # GridLAB-D followed the ramp, not a step: half-way up it, it is far closer to JAX's ramp than to the step.
    assert abs(gld_change[3, 1] - jax_change[3, 1]) < abs(gld_change[3, 1] - step_change[3, 1]) / 2
    # The fidelity report's settled gap (<= 4.5e-3 pu after the pool's single 3-5 % attacks, whose observed buses
    # settle 1.4-2.2 % off) is a share of the settled change, not a constant: GridLAB-D's settled voltages move
    # ~20-30 % further than JAX's. This -7 % combined attack settles ~2.5 % off, and its gap is held to the same
    # share, 30 % of the largest settled change; the GFM powers to 1 % of rating, as the Pset replay's.
    assert gap_v.max() < 0.3 * np.abs(jax_change[-1]).max()
    assert gap_p.max() < 0.01 and gap_q.max() < 0.01


@pytest.mark.slow
@pytest.mark.cosim
@pytest.mark.long
def test_the_replay_subcommand_replays_a_trained_run_on_gridlabd_and_resumes(tmp_path):
    """``python -m validate.gridlabd replay`` end to end on one test case (two GridLAB-D episodes): the report,
    its figures, and a second run that reads both cases back from ``cases/`` and writes the same verdicts."""
    import json

    from train.fedsac import main as train_main
    from validate.gridlabd.__main__ import main

    run = tmp_path / "run"
    tiny = ["--n-envs", "2", "--total-steps", "200", "--chunk", "25", "--checkpoint-every", "100"]
    tiny += ["--random-steps", "40", "--batch-size", "16", "--buffer-size", "200", "--quiet"]
    assert train_main([*tiny, "--out", str(run)]) == 0
    argv = ["replay", "--policy", str(run), "--cases", "1", "--workers", "1"]
    assert main(argv) == 0
    out = run / "gridlabd"
    summary = json.loads((out / "summary.json").read_text())
    assert sorted(p.name for p in (out / "cases").glob("*.npz")) == ["case000_agents.npz", "case000_none.npz"]
    assert sorted(p.name for p in (out / "owners").iterdir()) == ["MG1.npz", "MG2.npz", "MG3.npz"]
    for png in ("reward_histogram.png", "bus_voltages.png", "jax_vs_gridlabd.png"):
        assert (out / png).stat().st_size > 10_000
    gridlabd = summary["gridlabd"]
    print(f"\nGridLAB-D {gridlabd}\nJAX {summary['jax']}\ngap {summary['jax_vs_gridlabd_controlled']}")
    for mode in ("controller", "no_controller"):
        assert gridlabd[mode]["recovery_rate"] == float(np.mean(gridlabd[mode]["recovered"]))
        assert len(gridlabd[mode]["recovered"]) == 1 and gridlabd[mode]["wall_s_per_case"] > 0
    # The controlled episode on both engines: within the fidelity report's settled gaps (a few 1e-3 pu), with margin.
    assert (
        len(summary["jax_vs_gridlabd_controlled"]) == 1 and summary["jax_vs_gridlabd_controlled"][0]["rms_dv_pu"] < 0.02
    )
    assert main(argv) == 0  # resumed: both cases read back
    again = json.loads((out / "summary.json").read_text())
    assert again["gridlabd"]["controller"]["recovered"] == gridlabd["controller"]["recovered"]
    assert again["jax_vs_gridlabd_controlled"] == summary["jax_vs_gridlabd_controlled"]
    assert again["wall_s"] < summary["wall_s"] / 5


@pytest.mark.parametrize("listening", ["mean", pytest.param("median", marks=[pytest.mark.slow, pytest.mark.long])])
def test_messaging_owner_policies_exchange_messages_as_the_trained_agents_hear_them(tmp_path, islanded_case, listening):
    """A communicating policy on the consensus base exported to owner files, its owners run as the federates run
    them and exchange their messages and corrections as the federates do (each message about its steady state,
    and a correction of 0, before the first interval, then each interval's read in the next): the same
    corrections as the environment's, step by step through an attack, and a neighbour's message changes what an
    owner does, a neighbour's correction what it holds."""
    from jaxmg.rl.trainer import PRESETS, TrainConfig, make_trainer

    small = {**PRESETS["robust"], "n_envs": 2, "total_env_steps": 2, "buffer_size": 16, "message_size": 4}
    small |= {"consensus_base_gain": 0.4, "consensus_base_coupling": 0.1}
    trainer, params = make_trainer(islanded_case, TrainConfig(**small, message_listening=listening))
    env = trainer.deployed_env
    state = trainer.init(jax.random.key(4), params)
    owners = [OwnerPolicy.load(p) for p in export_owner_policies(env, trainer, state, tmp_path)]
    names = [o.microgrid for o in owners]
    assert all(o.message_size == 4 and set(o.neighbours) == set(names) - {o.microgrid} for o in owners)
    assert all(o.base_neighbours == o.neighbours and o.base_weights == (1.0, 1.0) for o in owners)
    controllers = [OwnerController(o, env.config.control_interval_s) for o in owners]
    sent = {o.microgrid: c.outgoing(1) for o, c in zip(owners, controllers, strict=True)}
    obs, env_state = env.reset_to(params.scenarios.take(0), params)
    width = env.observed_phases_per_agent

    @jax.jit
    def step(obs, env_state):  # the trained agents' deterministic action, then one interval
        action = trainer.policy_action(state.agents, state.stats, obs[None], jax.random.key(0), True)[0]
        obs, env_state, *_, info = env.step_env(env_state, action, params)
        return obs, env_state, info

    shared = dict.fromkeys(names, 0.0)  # the corrections each owner sent last
    for _ in range(15):
        reading = np.asarray(obs[:, :width], np.float64)
        heard = [c.hear([sent[nb] for nb in o.neighbours]) for o, c in zip(owners, controllers, strict=True)]
        pairs = enumerate(zip(owners, controllers, strict=True))
        ours = [c.step(reading[k], heard[k], [shared[nb] for nb in o.base_neighbours]) for k, (o, c) in pairs]
        sent = {o.microgrid: c.outgoing(1) for o, c in zip(owners, controllers, strict=True)}
        shared = dict(zip(names, ours, strict=True))
        obs, env_state, info = step(obs, env_state)
        theirs = np.asarray(info["applied_correction"]) / float(params.v_correction_scale)
        np.testing.assert_allclose(ours, theirs, atol=2e-5)
    assert np.any(np.asarray(info["armed"]))
    silent = controllers[0].hear([None] * len(owners[0].neighbours))
    assert owners[0].action(np.zeros(owners[0].observation_size) + 1.0, silent) != owners[0].action(
        np.zeros(owners[0].observation_size) + 1.0, heard[0]
    )
    assert owners[0].held(reading[0], 0.2, [0.2, 0.2]) != owners[0].held(reading[0], 0.2, [0.2, 0.6])


@pytest.mark.slow
def test_a_short_cosimulation_carries_the_owners_messages_over_lossy_late_links(tmp_path, islanded_case):
    """Owners whose policy sends learned messages on a consensus base, replayed through HELICS over message links that
    lose half the messages and make half of them late, and over set-point links one interval late: every correction
    is what the owners' own controllers answer to the voltages they were shown, to their neighbours' messages and
    corrections of the interval before (a late correction, and a lost one held at its last value, at the base's late
    share of its coupling), lost and late by the case's fault seed (exchanged here in Python as the protocol says),
    and to their GFMs' readback (at the base's readback gain while a GFM held another correction than its owner's
    last), so no message or correction arrived early, or late or lost otherwise."""
    import copy

    from jaxmg.rl.trainer import PRESETS, TrainConfig, make_trainer

    small = {**PRESETS["robust"], "n_envs": 2, "total_env_steps": 2, "buffer_size": 16, "message_size": 4}
    small |= {"consensus_base_gain": 0.8, "consensus_base_coupling": 0.3, "consensus_base_late_share": 0.5}
    small["consensus_base_hold_lost"] = True  # a lost correction: the last one heard, at the late share
    small["consensus_base_readback_gain"] = 0.2  # while its GFM holds an older correction: a quarter of the gain
    small["arming_level"] = 0.0  # always armed: every correction acts
    trainer, params = make_trainer(islanded_case, TrainConfig(**small))
    state = trainer.init(jax.random.key(4), params)
    owners = export_owner_policies(trainer.deployed_env, trainer, state, tmp_path / "owners")
    seed, rate = 4, 0.5  # this seed's draws, over the 3 intervals: 4 of 6 later messages late, 8 of 18 lost
    spec = _spec(fault_seed=seed, message_loss=rate, message_late=rate, correction_delay_steps=1)
    result = run_case(spec, tmp_path / "case.npz", owner_policies=owners, timeout_s=400)
    voltage, correction, v_pre = result["interval_voltage"], result["interval_correction"], result["v_pre"]
    sent_for = result["interval_correction_sent_for"]
    shown = np.concatenate([v_pre[None], voltage[:-1]])
    policies = [OwnerPolicy.load(path) for path in owners]
    controllers = [OwnerController(p, 0.1) for p in policies]
    assert all(p.base_readback_gain == 0.2 for p in policies)

    def sent(n: int) -> dict:  # every owner's message for interval n: about a reading 2 intervals old when late
        pairs = zip(policies, controllers, strict=True)
        return {p.microgrid: c.outgoing(2 if message_is_late(seed, p.agent, n, rate) else 1) for p, c in pairs}

    def arrived(p, sent_to: dict, neighbours, n: int) -> list:  # what p receives for n: None where lost
        return [None if message_is_lost(seed, p.agent, k, n, rate) else sent_to[nb] for k, nb in enumerate(neighbours)]

    # The corrections each owner sent, newest first (none before the first interval), and those its neighbours
    # hear for the next interval: the newest, or the one before it when late.
    messages, lost, history = sent(0), [], {p.microgrid: [0.0] for p in policies}
    shared = {p.microgrid: 0.0 for p in policies}
    ours_pu, read_back = np.zeros(correction.shape), []  # what each owner sent per interval; where the gain shows
    for n in range(3):
        heard = []
        for p, c in zip(policies, controllers, strict=True):
            heard.append(c.hear(arrived(p, messages, p.neighbours, n)))
            lost += [m is None for m in arrived(p, messages, p.neighbours, n)]
        for a, (p, c) in enumerate(zip(policies, controllers, strict=True)):
            stamped = [message_is_late(seed, j, n, rate) for j in p.base_neighbour_agents]  # at half the coupling
            inputs = ((shown[n, a] / v_pre[a]).ravel(), heard[a], arrived(p, shared, p.base_neighbours, n), stamped)
            # Its GFM held over the interval before another correction than the one it sent for that interval.
            own_late = n > 0 and abs(correction[n - 1, a] - ours_pu[n - 1, a]) > 1e-12
            prompt = copy.deepcopy(c).step(*inputs, False)
            ours = c.step(*inputs, own_late)
            read_back.append(own_late and abs(ours - prompt) > 1e-6)
            ours_pu[n, a] = ours * p.v_correction_scale_pu
            history[p.microgrid] = [ours, *history[p.microgrid]][:2]
        messages = sent(n + 1)
        shared = {p.microgrid: history[p.microgrid][int(message_is_late(seed, p.agent, n + 1, rate))] for p in policies}
    # Each GFM applied its owner's correction of the interval before (none before the first one arrived).
    expected = np.where(sent_for >= 0, ours_pu[np.maximum(sent_for, 0), np.arange(correction.shape[1])], 0.0)
    np.testing.assert_allclose(correction, expected, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(sent_for, np.arange(3)[:, None] - 1 + np.zeros(correction.shape, int))
    late = [message_is_late(seed, p.agent, n, rate) for p in policies for n in (1, 2)]
    assert 0 < sum(late) < len(late) and 0 < sum(lost) < len(lost)  # both faults, and messages that arrived
    assert any(read_back)  # the readback gain moved a correction the prompt gain would have moved otherwise
    assert np.any(correction != 0.0)
