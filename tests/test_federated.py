"""FedSAC with the owners in separate processes (train.federated): the messages, the secure sum over a key
agreement, the command's refusals, a whole run, and an owner killed mid-run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmg.errors import UsageError
from jaxmg.federation.links import Packet
from jaxmg.federation.server import (
    FEDERATED_AGGREGATORS,
    aggregate_vectors,
    flower_rounds,
    masked_vectors,
    pair_key,
    pair_keys_from,
    public_key,
)
from jaxmg.rl.aggregators import AGGREGATORS
from jaxmg.rl.secure_aggregation import FRACTION_BITS
from train import federated

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "--n-envs",
    "8",
    "--random-steps",
    "160",
    "--updates-per-iteration",
    "2",
    "--fed-start",
    "4",
    "--fed-every",
    "2",
    "--batch-size",
    "32",
]


def test_a_grid_packet_round_trips_and_a_wrong_size_is_refused():
    rng = np.random.default_rng(0)
    packet = Packet(7, rng.normal(size=(4, 3)), rng.normal(size=(4, 3)), rng.normal(size=4), np.array([0, 1, 0, 0.0]))
    back = Packet.decode(packet.encode(), 4, 3)
    assert back.iteration == 7
    for name in ("next_obs", "obs", "reward", "terminated"):
        np.testing.assert_array_equal(getattr(back, name), getattr(packet, name))
    with pytest.raises(ValueError, match="a grid packet of 29 values, expected 33"):
        Packet.decode(packet.encode()[:-4], 4, 3)


@pytest.mark.parametrize("name", [n for n in FEDERATED_AGGREGATORS if n not in ("secagg",)])
def test_the_server_applies_the_registrys_rule(name):
    rows = np.random.default_rng(1).normal(size=(5, 30)).astype(np.float32)
    key = jax.random.key(0)
    rule = AGGREGATORS[name]
    expected, _ = rule.update((jnp.asarray(rows), jnp.asarray(2 * rows)), (), key)
    for vector, aggregate in zip(aggregate_vectors(name, [rows, 2 * rows], key), expected, strict=True):
        np.testing.assert_array_equal(vector, np.asarray(aggregate[0]))


def test_masks_from_the_owners_key_agreement_cancel_and_hide_each_critic():
    owners, size = 4, 2000
    critics = np.random.default_rng(2).normal(scale=0.1, size=(owners, size)).astype(np.float32)
    keys = [public_key() for _ in range(owners)]
    config = {f"public_key_{j}": public for j, (_, public) in enumerate(keys)}  # what the server relays
    masked = np.stack(
        [
            masked_vectors(i, pair_keys_from(config, i, private), 3, [critics[i]])[0]
            for i, (private, _) in enumerate(keys)
        ]
    )
    # What the server sees says nothing of a critic; their sum is the owners' sum.
    for i in range(owners):
        seen = masked[i].astype(np.float64)
        assert abs(np.corrcoef(seen, critics[i])[0, 1]) < 0.1
    (mean,) = aggregate_vectors("secagg", [masked], jax.random.key(0))
    np.testing.assert_allclose(mean, critics.mean(axis=0), atol=2.0**-FRACTION_BITS)
    # Both sides of a pair derive the same key.
    np.testing.assert_array_equal(
        jax.random.key_data(pair_key(keys[0][0], keys[1][1])), jax.random.key_data(pair_key(keys[1][0], keys[0][1]))
    )


def test_the_rounds_are_the_aggregations_plus_delivery_and_keys():
    assert flower_rounds("mean", 39) == 40
    assert flower_rounds("secagg", 39) == 41


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--owners", "5"], "--owners 5: case ieee123_3mg has 3 microgrids"),
        (["--owners", "3", "--aggregator", "krum"], "--aggregator krum needs at least 5 owners"),
        (["--owners", "3", "--role", "owner", "--broker", "tcp://127.0.0.1:1", "--server", "x:1"], "--owner K"),
        (["--owners", "3", "--role", "grid"], "--role grid needs --broker"),
    ],
)
def test_the_command_refuses_what_cannot_run_in_one_line(argv, message, tmp_path):
    with pytest.raises(UsageError, match=message):
        args = federated.parse_args([*argv, "--out", str(tmp_path / "run")])
        federated.trainer_of(args)
    assert not (tmp_path / "run").exists()


def test_without_flower_the_command_names_the_extra_to_install_before_any_work(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "flwr", None)  # as if not installed: importlib finds no module
    assert federated.main(["--owners", "3", "--out", str(tmp_path / "run")]) == 2
    assert capsys.readouterr().err == (
        "error: train.federated: needs flwr (the optional extra 'federated'): "
        "pip install 'jaxmg-microgrids[federated]'\n"
    )
    assert not (tmp_path / "run").exists()
    # The grid process needs HELICS alone.
    federated.parse_args(["--owners", "3", "--role", "grid", "--broker", "tcp://127.0.0.1:1", "--out", str(tmp_path)])


def _alive(pids_file: Path) -> list[int]:
    alive = []
    for line in pids_file.read_text().splitlines():
        pid = int(line.split()[0])
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        alive.append(pid)
    return alive


@pytest.mark.slow
@pytest.mark.long  # over the CI budget in the slow tier: before a release
@pytest.mark.cosim
def test_a_federated_run_trains_and_leaves_a_run_folder_that_evaluation_reads(tmp_path):
    from jaxmg.runs.trained import load_trained

    out = tmp_path / "run"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "train.federated",
            "--owners",
            "3",
            "--aggregator",
            "median",
            "--total-steps",
            "480",
            *TINY,
            "--out",
            str(out),
            "--quiet",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert _alive(out / "processes" / "pids.txt") == []
    *_, trainer, state, step = load_trained(out)
    assert step == 60 and int(state.updates) == trainer.config.learning_updates == 80
    for leaf in jax.tree_util.tree_leaves(state.agents.critic):  # the last update is an aggregation step
        np.testing.assert_array_equal(np.asarray(leaf[0]), np.asarray(leaf[1]))
        np.testing.assert_array_equal(np.asarray(leaf[0]), np.asarray(leaf[2]))
    actor = jax.tree_util.tree_leaves(state.agents.actor)[0]
    assert not np.allclose(np.asarray(actor[0]), np.asarray(actor[1]))  # actors stay private and differ
    rounds = (out / "aggregation.jsonl").read_text().splitlines()
    assert len(rounds) == trainer.config.aggregation_rounds == 39


@pytest.mark.slow
@pytest.mark.cosim
@pytest.mark.long  # to keep CI in budget; the replays' process tests check the same cleanup in the slow tier
def test_killing_an_owner_mid_run_stops_the_run_and_leaves_no_process(tmp_path):
    out = tmp_path / "run"
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "train.federated",
            "--owners",
            "3",
            "--total-steps",
            "40000",
            *TINY,
            "--out",
            str(out),
            "--quiet",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        log = out / "aggregation.jsonl"
        deadline = time.monotonic() + 400
        while not (log.exists() and len(log.read_text().splitlines()) >= 3):  # training is under way
            assert process.poll() is None, process.communicate()[1][-3000:]
            assert time.monotonic() < deadline
            time.sleep(0.5)
        pids = {line.split()[1]: int(line.split()[0]) for line in (out / "processes/pids.txt").read_text().splitlines()}
        os.kill(pids["owner_MG2"], signal.SIGKILL)
        _, stderr = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode != 0
    assert "the owner_MG2 process exited with -9" in stderr and "\n" not in stderr.strip()
    assert _alive(out / "processes" / "pids.txt") == []
    assert not (out / "checkpoints").exists()  # no checkpoint of a run that did not finish


def _final_agents(run: Path):
    from jaxmg.runs.trained import load_trained

    *_, state, _ = load_trained(run)
    return jax.tree_util.tree_leaves((state.agents, state.stats))


@pytest.mark.slow
@pytest.mark.cosim
@pytest.mark.long
def test_a_federated_run_stopped_by_a_dead_owner_resumes_exactly_from_its_snapshots(tmp_path):
    flags = ["--owners", "3", "--total-steps", "480", *TINY, "--checkpoint-every", "10", "--quiet"]
    whole = tmp_path / "whole"
    done = subprocess.run(
        [sys.executable, "-m", "train.federated", *flags, "--out", str(whole)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    run = tmp_path / "stopped"
    process = subprocess.Popen(
        [sys.executable, "-m", "train.federated", *flags, "--out", str(run)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        snapshot = run / "owners" / "MG3" / "aggregation_20.msgpack"
        deadline = time.monotonic() + 400
        while not snapshot.exists():
            assert process.poll() is None, process.communicate()[1][-3000:]
            assert time.monotonic() < deadline
            time.sleep(0.2)
        pids = {line.split()[1]: int(line.split()[0]) for line in (run / "processes/pids.txt").read_text().splitlines()}
        os.kill(pids["owner_MG1"], signal.SIGKILL)
        process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode != 0 and not (run / "checkpoints").exists()
    resumed = subprocess.run(
        [sys.executable, "-m", "train.federated", *flags, "--out", str(run), "--resume"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resuming at aggregation" in resumed.stdout
    for a, b in zip(_final_agents(whole), _final_agents(run), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
