"""GridLAB-D replays at scale: cases as Dask tasks (``validate.cosim.scheduling``) and the corrections' link
(late by whole intervals, lossy) as the GridLAB-D federate sees it.

The link tests run the GridLAB-D federate's side of the exchange (:class:`OwnerExchange`) in this process
against real owner policy federates and a real broker, without stepping GridLAB-D, so that hundreds of
intervals take seconds.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jaxmg.errors import UsageError
from jaxmg.processes import ProcessGroup, free_port
from validate.cosim.orchestrator import start_owners
from validate.cosim.protocol import SpecError, message_is_late, message_is_lost
from validate.cosim.scheduling import Job, run_cases

sys.path.insert(0, str(Path(__file__).parent))
from test_gridlabd import _left_behind, _owner_policies, _pids, _processes, _spec

CASE_TIMEOUT_S = 600.0


def _link(tmp_path: Path, intervals: int, **faults) -> np.ndarray:
    """Per interval and owner, the interval whose correction the GFM applies (-1: none yet), over a link with
    ``faults`` (the spec's ``correction_delay_steps`` / ``correction_drop_prob``)."""
    from validate.gridlabd.federate import OwnerExchange

    spec = _spec(episode_steps=intervals, **faults)
    owners = _owner_policies(tmp_path)
    sent_for = []
    with ProcessGroup(tmp_path / "link") as group:
        spec = start_owners(group, spec, owners)
        exchange = OwnerExchange(spec)
        try:
            for n in range(intervals):
                exchange.exchange(n, n * spec.control_interval_s, [np.ones(9), np.ones(9), np.ones(9)])
                sent_for.append(exchange.sent_at.copy())
        finally:
            exchange.close()
    return np.array(sent_for)


@pytest.mark.cosim
# two intervals in the long tier, to keep the README's test command in budget (one interval stays)
@pytest.mark.parametrize("delay", [1, pytest.param(2, marks=[pytest.mark.slow, pytest.mark.long])])
def test_a_late_link_makes_every_correction_arrive_that_many_intervals_late(tmp_path, delay):
    sent_for = _link(tmp_path, 30, correction_delay_steps=delay)
    n = np.arange(30)[:, None]
    # No correction before the first one arrives, then each interval the one sent `delay` intervals before.
    assert np.all(sent_for == np.maximum(n - delay, -1))


@pytest.mark.slow
@pytest.mark.long  # in the long tier, to keep the README's test command in budget
@pytest.mark.cosim
def test_a_lossy_link_loses_corrections_at_its_rate_and_the_gfm_keeps_the_last(tmp_path):
    intervals, probability = 200, 0.3
    sent_for = _link(tmp_path, intervals, correction_drop_prob=probability)
    n = np.arange(intervals)[:, None]
    lost = sent_for != n  # without a delay an interval's correction arrives at once or never
    # 600 messages: the binomial's standard deviation is 11 drops; 4 of them either side.
    assert abs(lost.sum() - probability * lost.size) < 4 * np.sqrt(lost.size * probability * (1 - probability))
    # A lost correction leaves the last one received in force: the applied interval never goes back.
    assert np.all(np.diff(sent_for, axis=0) >= 0)
    assert np.all(sent_for <= n)


@pytest.mark.cosim
def test_without_faults_every_correction_arrives_in_its_own_interval(tmp_path):
    sent_for = _link(tmp_path, 20)
    assert np.all(sent_for == np.arange(20)[:, None])


def test_fault_fields_out_of_range_are_refused_naming_the_field():
    refused = (
        ("noise_std", -0.1),
        ("correction_delay_steps", 1.5),
        ("correction_drop_prob", 1.0),
        ("message_loss", 1.0),
        ("message_late", -0.5),
    )
    for field, value in refused:
        with pytest.raises(SpecError, match=field):
            _spec(**{field: value}).check_faults()
    _spec(noise_std=0.005, correction_delay_steps=1, correction_drop_prob=0.3, message_late=1.0).check_faults()


def test_message_faults_are_drawn_at_their_rates_from_the_case_seed_alone():
    intervals, probability = 2000, 0.3
    late = np.array([[message_is_late(7, a, n, probability) for n in range(intervals)] for a in range(3)])
    lost = np.array([[message_is_lost(7, 2, k, n, probability) for n in range(intervals)] for k in range(2)])
    for draws in (late, lost):  # 6,000 and 4,000 draws: within 4 standard deviations of the rate
        assert abs(draws.mean() - probability) < 4 * np.sqrt(probability * (1 - probability) / draws.size)
    assert late.tolist() == [[message_is_late(7, a, n, probability) for n in range(intervals)] for a in range(3)]
    assert not np.array_equal(late[0], late[1]) and not np.array_equal(lost[0], lost[1])  # each owner its own
    assert [message_is_late(8, 0, n, probability) for n in range(intervals)] != late[0].tolist()  # a seed's own
    assert not any(message_is_lost(7, 0, 0, n, 0.0) for n in range(100))
    assert all(message_is_late(7, 0, n, 1.0) for n in range(100))


def test_workers_and_a_scheduler_together_are_refused_in_one_line(tmp_path):
    from validate.gridlabd.__main__ import parse_args

    for command in ("fidelity", "replay --policy RUN", "suite --policy RUN", "attacks --policy RUN --attacks A"):
        argv = [*command.split(), "--workers", "2", "--scheduler", "tcp://127.0.0.1:8786", "--out", str(tmp_path)]
        with pytest.raises(UsageError, match=r"^--workers: a --scheduler's cluster has its own workers"):
            parse_args(argv)


def test_each_report_takes_its_own_flags_and_defaults_to_its_own_folder(tmp_path):
    from validate.gridlabd.__main__ import parse_args

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    replay = parse_args(["replay", "--policy", str(run)])
    assert (replay.out, replay.cases, replay.seed, replay.workers) == (run / "gridlabd", 4, None, 2)
    suite = parse_args(["suite", "--policy", str(run), "--scheduler", "tcp://127.0.0.1:8786"])
    assert (suite.out, suite.cases_per_family, suite.scheduler) == (run / "gridlabd_suite", 5, "tcp://127.0.0.1:8786")
    attacks = parse_args(["attacks", "--policy", str(run), "--attacks", "worst.json", "--cases", "6"])
    assert (attacks.out, attacks.cases, attacks.attacks) == (run / "gridlabd_attacks", 6, Path("worst.json"))
    assert parse_args(["fidelity", "--workers", "1"]).out == Path("fidelity")
    for argv, flag in ((["suite"], "--policy"), (["attacks", "--policy", str(run)], "--attacks")):
        with pytest.raises(UsageError, match=f"^the following arguments are required: {flag}$"):
            parse_args(argv)
    with pytest.raises(UsageError, match=r"unrecognized arguments: --seed 3"):
        parse_args(["suite", "--policy", str(run), "--seed", "3"])  # a flag of another subcommand


def _without_timings(result: dict) -> dict:
    return {key: value for key, value in result.items() if key not in ("wall_s", "cost_s")}


def _jobs(tmp_path: Path) -> list[Job]:
    owners = tuple(_owner_policies(tmp_path))
    return [
        Job("controlled", _spec(episode_steps=3), owners),
        Job("uncontrolled", _spec(episode_steps=3, dv=0.03)),
        Job("late_link", _spec(episode_steps=3, correction_delay_steps=1, noise_std=0.002, fault_seed=7), owners),
    ]


@pytest.mark.slow
@pytest.mark.cosim
@pytest.mark.long
def test_cases_give_the_same_results_on_one_worker_two_workers_and_a_separate_scheduler(tmp_path):
    one, _ = run_cases(_jobs(tmp_path), tmp_path / "one", workers=1, label="1", timeout_s=CASE_TIMEOUT_S)
    two, _ = run_cases(_jobs(tmp_path), tmp_path / "two", workers=2, label="2", timeout_s=CASE_TIMEOUT_S)
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    with ProcessGroup(tmp_path / "cluster") as group:  # as a user starts a cluster, here on loopback
        group.start(
            "scheduler",
            [
                sys.executable,
                "-m",
                "distributed.cli.dask_scheduler",
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
                "--no-dashboard",
            ],
        )
        group.start(
            "worker",
            [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1", "--no-dashboard"],
        )
        remote, _ = run_cases(
            _jobs(tmp_path), tmp_path / "remote", workers=1, scheduler=address, label="r", timeout_s=CASE_TIMEOUT_S
        )
    for name in one:
        for other in (two, remote):
            first, second = _without_timings(one[name]), _without_timings(other[name])
            assert first.keys() == second.keys()
            for key in first:
                np.testing.assert_array_equal(first[key], second[key], err_msg=f"{name}.{key}")
    # The late link: the first interval's correction is none, the next ones are one interval old.
    np.testing.assert_array_equal(one["late_link"]["interval_correction_sent_for"][:, 0], [-1, 0, 1])
    assert np.all(one["late_link"]["interval_correction"][0] == 0.0)


def test_the_integral_owner_federate_acts_as_the_jax_integral_controller(tmp_path, env_and_params):
    """The suite's integral controller on GridLAB-D: its owner files, through the federate's controller, send
    the corrections of :func:`jaxmg.env.controllers.integral_controller` on the same readings, alarm included."""
    import jax

    from jaxmg.env.controllers import integral_controller
    from validate.cosim.owner_policy import OwnerController, export_integral_owners, load_owner

    env, params = env_and_params
    env = env.with_arming_level(0.006)
    policy, carry = integral_controller(env, params, gain=0.4)
    owners = [
        OwnerController(load_owner(p), env.config.control_interval_s)
        for p in export_integral_owners(env, 0.4, tmp_path)
    ]
    rng = np.random.default_rng(2)
    # A quiet start (the alarm stays off), then a sag on MG2's buses that arms it, then noise around it.
    readings = 1.0 + 0.001 * rng.normal(size=(12, 3, 9))
    readings[4:, 1] -= 0.02
    step = jax.jit(policy)
    for t in range(12):
        obs = np.zeros((env.n_agents, env.observation_size), np.float32)
        obs[:, : env.observed_phases_per_agent] = readings[t]
        expected, carry = step(jax.numpy.asarray(obs), carry)
        actual = [owner.step(readings[t, a]) for a, owner in enumerate(owners)]
        np.testing.assert_allclose(
            actual, np.asarray(expected), rtol=1e-5, atol=1e-6, err_msg=f"interval {t}"
        )  # float32 in JAX
    assert actual[1] > 0.1 and actual[0] == 0.0  # MG2 corrects the sag; MG1's alarm never fired


_CLIENT = """
import sys
from pathlib import Path
sys.path.insert(0, {tests!r})
from test_gridlabd import _spec
from validate.cosim.scheduling import Job, run_cases
if __name__ == "__main__":
    run_cases([Job("long", _spec(episode_steps=40))], Path({folder!r}), workers=1, label="k", timeout_s=600)
"""


def _children(pid: int) -> list[int]:
    return [child for child, _, parent, _ in _processes() if parent == pid]


@pytest.mark.slow
@pytest.mark.cosim
def test_killing_the_replay_outright_mid_case_leaves_no_process(tmp_path):
    """SIGKILL of the program that holds the local cluster: its Dask workers, and the case's broker and
    GridLAB-D federate, die with it."""
    script = tmp_path / "client.py"
    script.write_text(_CLIENT.format(tests=str(Path(__file__).parent), folder=str(tmp_path / "cases")))
    root = Path(__file__).parents[1]
    client = subprocess.Popen([sys.executable, str(script)], cwd=root, env={**os.environ, "PYTHONPATH": str(root)})
    pids_file = tmp_path / "cases" / "long" / "pids.txt"
    deadline = time.monotonic() + 180
    while not (pids_file.exists() and "gridlabd" in pids_file.read_text()) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert pids_file.exists(), "the case never started"
    time.sleep(2.0)
    workers = [p for child in _children(client.pid) for p in (child, *_children(child))]
    client.send_signal(signal.SIGKILL)
    client.wait()
    pids = _pids(tmp_path / "cases" / "long") + workers
    deadline = time.monotonic() + 30
    while _left_behind(pids) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not _left_behind(pids)


def test_the_gridlabd_suite_tabulates_only_the_controllers_replayed():
    from validate.gridlabd import suite

    row = {"gridlabd_recovery_rate": 0.0, "jax_recovery_rate": 1.0, "verdicts_agree": 0.0}
    lines = suite._markdown({"noise_0p5_delay_1": {"integral": row}}, {}, 5, ("integral",))
    assert lines[2] == "| family | integral GridLAB-D | integral JAX | agree |"
    assert lines[3] == "|---|---|---|---|" and lines[4] == "| noise_0p5_delay_1 | 0% | 100% | 0% |"
    from jaxmg.errors import UsageError
    from validate.gridlabd.__main__ import parse_args

    with pytest.raises(UsageError) as refused:  # a controller it does not know: one line
        parse_args(["suite", "--policy", "x", "--controllers", "integral,pid"])
    assert str(refused.value) == "argument --controllers: 'pid' is not one of fedsac, integral"


def test_a_suite_that_would_lose_every_message_is_refused_before_anything_runs(tmp_path):
    import argparse

    from validate.gridlabd import suite

    args = argparse.Namespace(message_loss=1.0, message_late=0.0, policy=tmp_path / "run", out=tmp_path / "out")
    with pytest.raises(UsageError, match=r"^--message-loss 1: must be below 1, as a replay's case spec takes it$"):
        suite.run(args)
    assert not (tmp_path / "out").exists()
