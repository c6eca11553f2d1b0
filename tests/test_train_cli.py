"""train.fedsac: a run killed with SIGKILL and resumed ends exactly where an uninterrupted run ends, and
checkpoints that are damaged or from another network case are refused."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxmg.grid.case import network_data_root
from train import checkpoint as ckpt

ARGS = [
    "--n-envs",
    "8",
    "--total-steps",
    "3200",
    "--chunk",
    "25",
    "--checkpoint-every",
    "100",
    "--random-steps",
    "320",
    "--batch-size",
    "64",
    "--buffer-size",
    "4000",
    "--quiet",
]
FINAL = 3200 // 8


def _train(out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "train.fedsac", *ARGS, "--out", str(out), *extra],
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("uninterrupted")
    done = _train(out)
    assert done.returncode == 0, done.stderr
    return out


def _state(folder: Path, step: int, env_and_params):
    from jaxmg.rl.trainer import Trainer

    env, params = env_and_params
    _, record = ckpt.latest_record(folder)
    trainer = Trainer(env, ckpt.config_from_json(record["config"]))
    return ckpt.restore(folder, step, trainer.init(jax.random.PRNGKey(0), params))


def test_sigkill_then_resume_equals_the_uninterrupted_run(tmp_path, uninterrupted, env_and_params):
    out = tmp_path / "killed"
    process = subprocess.Popen(
        [sys.executable, "-m", "train.fedsac", *ARGS, "--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 300
    while not (out / "checkpoints" / "200").exists() and process.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    kept = sorted(int(p.name) for p in (out / "checkpoints").iterdir() if p.name.isdigit())
    assert kept and kept[-1] < FINAL, f"the run was not interrupted (checkpoints {kept})"
    done = _train(out, "--resume")
    assert done.returncode == 0, done.stderr
    a, b = _state(uninterrupted, FINAL, env_and_params), _state(out, FINAL, env_and_params)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    rows = (out / "progress.csv").read_text().splitlines()
    assert len(rows) == 1 + FINAL // 25  # the rows after the kill's checkpoint were replaced, not repeated


def test_a_damaged_checkpoint_is_refused(tmp_path, uninterrupted, monkeypatch, capsys, env_and_params):
    out = tmp_path / "damaged"
    shutil.copytree(uninterrupted, out)
    state = out / "checkpoints" / str(FINAL) / "state"
    for data in (state / "d", state / "ocdbt.process_0"):  # the array data is lost, the metadata stays
        shutil.rmtree(data)
    monkeypatch.setattr("train.fedsac.make", lambda case: env_and_params)
    from train.fedsac import main

    assert main([*ARGS, "--out", str(out), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "damaged or incomplete" in err and str(out) in err


def test_a_checkpoint_of_another_case_is_refused(tmp_path, uninterrupted, monkeypatch, capsys):
    root = tmp_path / "network_data"
    shutil.copytree(network_data_root(), root)
    loads = root / "ieee123_3mg" / "case.toml"
    loads.write_text(loads.read_text().replace("scale = 0.8", "scale = 0.75", 1))
    monkeypatch.setenv("JAXMG_NETWORK_DATA", str(root))
    from train.fedsac import main

    assert main([*ARGS, "--out", str(uninterrupted), "--resume"]) == 2
    assert "data fingerprint" in capsys.readouterr().err


def test_a_fresh_run_will_not_overwrite_checkpoints(uninterrupted, capsys):
    from train.fedsac import main

    assert main([*ARGS, "--out", str(uninterrupted)]) == 2
    assert "already holds checkpoints" in capsys.readouterr().err
