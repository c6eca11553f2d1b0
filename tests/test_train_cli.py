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

from jaxmg.errors import UsageError
from jaxmg.grid.case import network_data_root
from jaxmg.runs import checkpoint as ckpt

FINAL = 3200 // 8


def _train(args: list[str], out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "train.fedsac", *args, "--out", str(out), *extra],
        capture_output=True,
        text=True,
        timeout=600,
    )


def _cached(env_and_params):
    """``make_trainer`` on the session's environment (its model is built once)."""
    from jaxmg.rl.trainer import make_trainer

    return lambda case, config: make_trainer(case, config, base=env_and_params)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, train_args):
    out = tmp_path_factory.mktemp("uninterrupted")
    done = _train(train_args, out)
    assert done.returncode == 0, done.stderr
    return out


def _state(folder: Path, step: int, env_and_params):
    from jaxmg.rl.trainer import make_trainer

    _, record = ckpt.latest_record(folder)
    config = ckpt.config_from_json(record["config"])
    trainer, params = make_trainer(ckpt.recorded_case(record, folder), config, base=env_and_params)
    return _keys_as_data(ckpt.restore(folder, step, trainer.init(jax.random.key(0), params)))


def _keys_as_data(state):
    """``state`` with its typed keys (the trainer's, and each environment's in its state) as their data, which has
    a NumPy view to compare."""
    return jax.tree_util.tree_map(
        lambda leaf: jax.random.key_data(leaf) if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key) else leaf,
        state,
    )


@pytest.mark.slow
@pytest.mark.long  # tests/test_fault_injection.py kills at random moments in the slow tier
def test_sigkill_then_resume_equals_the_uninterrupted_run(tmp_path, uninterrupted, env_and_params, train_args):
    out = tmp_path / "killed"
    process = subprocess.Popen(
        [sys.executable, "-m", "train.fedsac", *train_args, "--out", str(out)],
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
    done = _train(train_args, out, "--resume")
    assert done.returncode == 0, done.stderr
    a, b = _state(uninterrupted, FINAL, env_and_params), _state(out, FINAL, env_and_params)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    rows = (out / "progress.csv").read_text().splitlines()
    assert len(rows) == 1 + FINAL // 25  # the rows after the kill's checkpoint were replaced, not repeated


@pytest.mark.slow
def test_a_damaged_newest_checkpoint_is_passed_over_and_the_run_resumes_exactly(
    tmp_path, uninterrupted, monkeypatch, capsys, env_and_params, train_args
):
    out = tmp_path / "damaged"
    shutil.copytree(uninterrupted, out)
    state = out / "checkpoints" / str(FINAL) / "state"
    for data in (state / "d", state / "ocdbt.process_0"):  # the array data is lost, the metadata stays
        shutil.rmtree(data)
    monkeypatch.setattr("train.fedsac.make_trainer", _cached(env_and_params))
    from train.fedsac import main

    assert main([*train_args, "--out", str(out), "--resume"]) == 0
    err = capsys.readouterr().err
    assert f"note: {out}: checkpoint {FINAL} is damaged (state/" in err and "resuming from it" in err
    assert (out / "damaged" / str(FINAL)).is_dir()  # kept, out of the resumed run's way
    for a, b in zip(
        jax.tree_util.tree_leaves(_state(out, FINAL, env_and_params)),
        jax.tree_util.tree_leaves(_state(uninterrupted, FINAL, env_and_params)),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # With every checkpoint damaged nothing can be resumed: one line naming each.
    for step in (p.name for p in (out / "checkpoints").iterdir() if p.name.isdigit()):
        (out / "checkpoints" / step / "record" / "commit_success.txt").unlink()
    assert main([*train_args, "--out", str(out), "--resume"]) == 2
    line = _one_line_error(capsys)
    assert line.startswith(f"error: {out}: no intact checkpoint (checkpoint {FINAL}: ")


@pytest.mark.slow
def test_a_checkpoint_of_another_case_is_refused(tmp_path, uninterrupted, monkeypatch, capsys, train_args):
    root = tmp_path / "network_data"
    shutil.copytree(network_data_root(), root)
    loads = root / "ieee123_3mg" / "case.toml"
    loads.write_text(loads.read_text().replace("scale = 0.8", "scale = 0.75", 1))
    monkeypatch.setenv("JAXMG_NETWORK_DATA", str(root))
    from train.fedsac import main

    assert main([*train_args, "--out", str(uninterrupted), "--resume"]) == 2
    assert "data fingerprint" in capsys.readouterr().err


@pytest.mark.slow
def test_a_fresh_run_will_not_overwrite_checkpoints(uninterrupted, capsys, train_args):
    from train.fedsac import main

    assert main([*train_args, "--out", str(uninterrupted)]) == 2
    assert "already holds checkpoints" in capsys.readouterr().err


# --- fast tier: flags, configs, resuming with other flags, failed solves ---

TINY = ["--n-envs", "4", "--total-steps", "80", "--chunk", "10", "--checkpoint-every", "10"]
TINY += ["--random-steps", "40", "--batch-size", "16", "--buffer-size", "200", "--quiet"]


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, env_and_params):
    """A 20-iteration run trained in-process (the session's environment stands in for the case's)."""
    from train.fedsac import main

    out = tmp_path_factory.mktemp("tiny")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr("train.fedsac.make_trainer", _cached(env_and_params))
        assert main([*TINY, "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize(
    ("flags", "named"),
    [
        (["--chunk", "0"], "--chunk"),
        (["--checkpoint-every", "0"], "--checkpoint-every"),
        (["--n-envs", "0"], "--n-envs"),
        (["--total-steps", "-5"], "--total-steps"),
        (["--updates-per-iteration", "0"], "--updates-per-iteration"),
        (["--buffer-size", "0"], "--buffer-size"),
        (["--batch-size", "0"], "--batch-size"),
        (["--random-steps", "-1"], "--random-steps"),
        (["--fed-start", "-1"], "--fed-start"),
        (["--fed-every", "0"], "--fed-every"),
        (["--twin-fraction", "1.5"], "--twin-fraction"),
        (["--learning-rate", "0"], "--learning-rate"),
        (["--max-nonconverged", "nan"], "--max-nonconverged"),
        (["--n-envs", "8", "--total-steps", "4"], "--total-steps"),
        (["--aggregator", "krum"], "--aggregator"),
        (["--mode", "federated"], "--mode"),
    ],
)
def test_a_bad_flag_gets_one_line(flags, named, tmp_path, capsys):
    from train.fedsac import main

    assert main([*flags, "--out", str(tmp_path / "run")]) == 2
    assert named in _one_line_error(capsys)
    assert not (tmp_path / "run").exists()


def test_an_output_folder_that_cannot_be_made_gets_one_line(tmp_path, capsys):
    from train.fedsac import main

    (tmp_path / "file").write_text("")
    for out in ("/proc/jaxmg_x", str(tmp_path / "file" / "run")):
        assert main([*TINY, "--out", out]) == 2
        assert _one_line_error(capsys).startswith(f"error: --out {out}: cannot create the folder")


def test_a_case_without_or_with_a_bad_environment_file_gets_one_line(tmp_path, capsys):
    from train.fedsac import main

    assert main([*TINY, "--case", "ieee123", "--out", str(tmp_path / "a")]) == 2
    assert "environment.toml" in _one_line_error(capsys) and not (tmp_path / "a").exists()
    root = tmp_path / "data"
    for name in ("ieee123", "ieee123_3mg"):
        shutil.copytree(network_data_root() / name, root / name)
    env_file = root / "ieee123_3mg" / "environment.toml"
    env_file.write_text(env_file.read_text().replace("episode_steps = 40", "episode_steps = 0"))
    assert main([*TINY, "--case", str(root / "ieee123_3mg"), "--out", str(tmp_path / "b")]) == 2
    assert "timing.episode_steps" in _one_line_error(capsys) and not (tmp_path / "b").exists()
    env_file.write_text("[timing\n")
    assert main([*TINY, "--case", str(root / "ieee123_3mg"), "--out", str(tmp_path / "b")]) == 2
    assert "(toml)" in _one_line_error(capsys)


def test_modes_are_aliases_of_learners_and_aggregator():
    from jaxmg.rl.trainer import MODES
    from train.fedsac import config_from_args, parse_args

    assert config_from_args(parse_args([])) == config_from_args(parse_args(["--mode", "fed"]))
    for mode, preset in MODES.items():
        config = config_from_args(parse_args(["--mode", mode]))
        assert (config.learners, config.aggregator, config.twin_fraction) == tuple(preset.values())
    explicit = config_from_args(parse_args(["--learners", "per_agent", "--aggregator", "none", "--twin-fraction", "1"]))
    assert explicit == config_from_args(parse_args(["--mode", "decentralized"]))
    schedule = config_from_args(parse_args(["--fed-start", "7", "--fed-every", "3", "--twin-fraction", "0.25"]))
    assert (schedule.fed_start, schedule.fed_every, schedule.twin_fraction) == (7, 3, 0.25)


def test_the_training_length_is_the_presets_unless_given():
    from jaxmg.rl.trainer import PRESETS, TrainConfig
    from train.fedsac import config_from_args, parse_args

    assert config_from_args(parse_args([])).total_env_steps == PRESETS["robust"]["total_env_steps"]
    paper = config_from_args(parse_args(["--preset", "paper"]))
    assert paper == TrainConfig() and paper.total_env_steps == PRESETS["paper"]["total_env_steps"]
    assert config_from_args(parse_args(["--total-steps", "5000"])).total_env_steps == 5000


def test_configs_round_trip_through_json_by_their_type_hints():
    import json

    from jaxmg.rl.sac import SACConfig
    from jaxmg.rl.trainer import TrainConfig

    config = TrainConfig(
        learners="central", aggregator="none", fed_every=3, twin_fraction=1.0, sac=SACConfig(hidden=(32, 16, 8))
    )
    data = json.loads(json.dumps(ckpt.config_to_json(config)))
    assert ckpt.config_from_json(data) == config
    del data["max_nonconverged_fraction"]  # a field the run predates takes its default
    assert ckpt.config_from_json(data).max_nonconverged_fraction == TrainConfig().max_nonconverged_fraction
    legacy = {k: v for k, v in ckpt.config_to_json(TrainConfig()).items() if k not in ("learners", "aggregator")}
    assert ckpt.config_from_json({**legacy, "mode": "decentralized"}).aggregator == "none"
    with pytest.raises(ckpt.CheckpointError, match="unknown field"):
        ckpt.config_from_json({**data, "colour": "blue"})
    with pytest.raises(ckpt.CheckpointError, match="aggregator"):
        ckpt.config_from_json({**data, "aggregator": "bulyan"})


def test_the_progress_bar_keeps_the_last_finite_return():
    from train.fedsac import last_finite

    shown = {"MG1": float("nan"), "MG2": float("nan")}
    shown = last_finite(shown, {"return_MG1": -1.5, "return_MG2": float("nan")})
    shown = last_finite(shown, {"return_MG1": float("nan"), "return_MG2": -2.0})
    assert shown == {"MG1": -1.5, "MG2": -2.0}


@pytest.mark.slow
def test_resume_with_a_larger_total_extends_the_run(tmp_path, tiny_run, monkeypatch, capsys, env_and_params):
    from train.fedsac import main

    out = tmp_path / "extended"
    shutil.copytree(tiny_run, out)
    monkeypatch.setattr("train.fedsac.make_trainer", _cached(env_and_params))
    assert main([*TINY, "--out", str(out), "--resume", "--total-steps", "120"]) == 0
    err = capsys.readouterr().err
    assert "--total-steps 120 extends the run from 80 env-steps" in err
    step, record = ckpt.latest_record(out)
    assert step == 30 and record["config"]["total_env_steps"] == 120
    assert len((out / "progress.csv").read_text().splitlines()) == 1 + 3


def test_a_one_reading_history_saves_and_restores_bit_for_bit(tmp_path, env_and_params):
    """A one-reading history (the paper preset's) keeps an empty array of past readings, which orbax cannot
    write: the checkpoint stores it as nothing and the restore takes it from the config's shapes."""
    from jaxmg.rl.trainer import TrainConfig, Trainer

    env, params = env_and_params
    trainer = Trainer(env, TrainConfig(n_envs=4, observation_history=1))
    state = trainer.init(jax.random.key(0), params)
    assert state.env_state.history.older.size == 0
    checkpoints = ckpt.manager(tmp_path)
    ckpt.save(checkpoints, state, {"iteration": 0})
    checkpoints.close()
    restored = ckpt.restore(tmp_path, 0, trainer.init(jax.random.key(1), params))
    leaves = [jax.tree_util.tree_leaves(_keys_as_data(tree)) for tree in (state, restored)]
    for saved, back in zip(*leaves, strict=True):
        assert saved.shape == back.shape and np.array_equal(np.asarray(saved), np.asarray(back))


@pytest.mark.slow
@pytest.mark.long  # the save and restore of the one-reading history are in the default tier (the test above)
def test_the_paper_preset_trains_checkpoints_and_resumes(tmp_path, monkeypatch, capsys, env_and_params):
    from train.fedsac import main

    monkeypatch.setattr("train.fedsac.make_trainer", _cached(env_and_params))
    out = tmp_path / "paper"
    assert main(["--preset", "paper", *TINY, "--out", str(out)]) == 0
    assert main(["--preset", "paper", *TINY, "--out", str(out), "--resume", "--total-steps", "120"]) == 0
    assert "error" not in capsys.readouterr().err
    step, _ = ckpt.latest_record(out)
    assert step == 30 and _state(out, step, env_and_params).env_state.history.older.shape[-3] == 0


def test_resume_says_which_flags_it_ignores(tiny_run, monkeypatch, capsys, env_and_params):
    from train.fedsac import main

    monkeypatch.setattr("train.fedsac.make_trainer", _cached(env_and_params))
    flags = [*TINY, "--out", str(tiny_run), "--resume", "--batch-size", "32", "--seed", "5", "--mode", "centralized"]
    assert main(flags) == 0
    notes = [line for line in capsys.readouterr().err.splitlines() if line.startswith("note: ")]
    assert sorted(notes) == [
        "note: --aggregator none ignored: the checkpoint's run has mean",
        "note: --batch-size 32 ignored: the checkpoint's run has 16",
        "note: --learners central ignored: the checkpoint's run has per_agent",
        "note: --seed 5 ignored: the checkpoint's run has 0",
        "note: --twin-fraction 1.0 ignored: the checkpoint's run has 0.5",
    ]
    assert ckpt.latest_record(tiny_run)[0] == 20


def test_training_stops_past_the_share_of_failed_solves(tmp_path, monkeypatch, capsys, env_and_params):
    from train.fedsac import main

    monkeypatch.setattr("train.fedsac.make_trainer", _cached(env_and_params))
    monkeypatch.setattr("train.fedsac.nonconverged_share", lambda metrics, n_envs: 0.05)
    assert main([*TINY, "--out", str(tmp_path / "run")]) == 1
    line = _one_line_error(capsys)
    assert "5.00% of the solves did not converge" in line and "max_nonconverged_fraction 1.00%" in line


# --- the options: declared once, presets and users' config files ---

# The configs the named presets resolved to before they were files (captured from that code's config_from_args).
SHARED = {
    "learners": "per_agent",
    "aggregator": "mean",
    "twin_fraction": 0.5,
    "n_envs": 256,
    "updates_per_iteration": 4,
    "random_env_steps": 10240,
    "buffer_size": 1000000,
    "fed_start": 100,
    "fed_every": 10,
    "max_nonconverged_fraction": 0.01,
    "adversarial_sensor_pu": 0.0,
    "adversarial_weight": 1.0,
    "poisoning": "none",
    "poisoned_owner": 0,
    "dp_clip_norm": 0.0,
    "dp_noise_multiplier": 0.0,
    # Learned messages, off (added after the presets became files).
    "message_size": 0,
    "message_loss": 0.25,
    "message_late": 0.25,
    "message_listening": "mean",
    "message_dp_clip_norm": 0.0,
    "message_dp_noise_multiplier": 0.0,
    "vertical_embedding": 0,
    "vertical_rule": "mean",
    # Adversarial training against whole-episode attacks, off.
    "adversarial_attacks": "",
    "adversarial_share": 0.25,
    "adversarial_every": 50,
    "adversarial_steps": 10,
    # The monotone actor, off.
    "monotone_actor": False,
    # The neighbourhood reward, off.
    "neighbour_reward": 0.0,
    # The consensus base controller, off.
    "consensus_base_gain": 0.0,
    "consensus_base_coupling": 0.0,
    "consensus_base_late_share": 1.0,
    "consensus_base_hold_lost": False,
    "consensus_base_dead_band": 0.0,
    "consensus_base_readback_gain": 0.0,
    "consensus_base_faulty_links": False,
    "reward_margin": 0.0,
    "sac": {
        "batch_size": 256,
        "gamma": 0.99,
        "hidden": (64, 64),
        "initial_alpha": 1.0,
        "learning_rate": 0.0003,
        "tau": 0.005,
    },
}
PRESET_CONFIGS = {
    "robust": {
        **SHARED,
        "action_mode": "incremental",
        "observation_scaling": "band",
        "randomize": True,
        "benign_episodes": True,
        "arming_level": 0.006,
        "tracking_weight": 10.0,
        "actor_sees_correction": False,
        "observation_history": 3,
        "total_env_steps": 150000,
    },
    "paper": {
        **SHARED,
        "action_mode": "absolute",
        "observation_scaling": "running",
        "randomize": False,
        "benign_episodes": False,
        "arming_level": 0.0,
        "tracking_weight": 0.0,
        "actor_sees_correction": True,
        "observation_history": 1,
        "total_env_steps": 1000000,
    },
}


def _extending_parsers():
    """train.fedsac's parser and those of the commands that take its training flags."""
    import train.experiments as experiments
    from train import federated, fedsac

    commands = experiments.build_parser()._subparsers._group_actions[0].choices
    return {
        "train.fedsac": fedsac.build_parser(),
        "train.experiments seeds": commands["seeds"],
        "train.experiments poisoning": commands["poisoning"],
        "train.experiments paper": commands["paper"],
        "train.federated": federated.build_parser(),
    }


def test_every_option_is_declared_once():
    import ast
    import dataclasses
    import inspect

    from jaxmg.rl import options
    from jaxmg.rl.sac import SACConfig
    from jaxmg.rl.trainer import TrainConfig
    from train import fedsac

    fields = [f for f in dataclasses.fields(TrainConfig) if f.name != "sac"]
    assert all(options.METADATA_KEY in f.metadata for f in fields)  # every field but the nested config
    declared = list(options.declared(TrainConfig))
    assert [d.path for d in declared] == [f.name for f in fields] + [
        "sac.learning_rate",
        "sac.batch_size",
        "sac.initial_alpha",
    ]
    config_flags = {d.flag for d in declared}
    assert len(config_flags) == len(declared) == len(fedsac.FLAGS)
    # Each option is one flag of train.fedsac (booleans with their --no- form), and no parser that takes
    # train.fedsac's flags holds a flag twice.
    actions = {a.dest: a for a in fedsac.build_parser()._actions}
    for item in declared:
        expected = [item.flag, f"--no-{item.flag[2:]}"] if item.kind is bool else [item.flag]
        assert actions[item.dest].option_strings == expected
    for name, parser in _extending_parsers().items():
        strings = [s for a in parser._actions for s in a.option_strings]
        assert len(strings) == len(set(strings)), name
    # No add_argument names an option's flag outside the generator (jaxmg.rl.options.add_flags).
    root = Path(__file__).resolve().parents[1]
    for path in sorted([*(root / "train").rglob("*.py"), *(root / "jaxmg").rglob("*.py")]):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "add_argument" and node.args:
                first = node.args[0]
                assert not (isinstance(first, ast.Constant) and first.value in config_flags), (path, first.value)
    # No bound is checked by hand: the configs' __post_init__ keep only the rules between fields.
    for source in (inspect.getsource(TrainConfig.__post_init__), inspect.getsource(SACConfig.__post_init__)):
        assert "must" not in source and "< 0" not in source and "< 1" not in source


def test_a_bound_is_checked_by_the_config_and_named_by_its_flag():
    from jaxmg.rl.sac import SACConfig
    from jaxmg.rl.trainer import TrainConfig
    from train.fedsac import parse_args

    with pytest.raises(ValueError, match=r"^twin_fraction must be in \[0, 1\], got 1.5$"):
        TrainConfig(twin_fraction=1.5)
    with pytest.raises(ValueError, match=r"^batch_size must be at least 1, got 0$"):
        SACConfig(batch_size=0)
    with pytest.raises(ValueError, match=r"^arming_level must be in \[0, 0.01\), got 0.02$"):
        TrainConfig(arming_level=0.02)
    with pytest.raises(UsageError, match=r"^--total-steps 4: less than one step of the --n-envs 8 environments$"):
        parse_args(["--n-envs", "8", "--total-steps", "4"])
    with pytest.raises(UsageError, match=r"^--adversarial-sensor needs --observation-scaling 'band'"):
        parse_args(["--preset", "paper", "--adversarial-sensor", "0.002"])


@pytest.mark.parametrize("name", sorted(PRESET_CONFIGS))
def test_every_preset_file_resolves_to_the_presets_config(name):
    import dataclasses

    from jaxmg.rl.trainer import PRESET_FOLDER, PRESETS, TrainConfig
    from train.fedsac import config_from_args, parse_args

    assert sorted(PRESETS) == sorted(PRESET_CONFIGS)
    by_name = dataclasses.asdict(config_from_args(parse_args(["--preset", name])))
    as_file = dataclasses.asdict(config_from_args(parse_args(["--config", str(PRESET_FOLDER / f"{name}.toml")])))
    assert by_name == as_file == PRESET_CONFIGS[name]
    assert dataclasses.asdict(TrainConfig(**PRESETS[name], twin_fraction=0.5)) == PRESET_CONFIGS[name]


def test_a_users_config_file_goes_over_the_preset_and_under_the_mode_and_flags(tmp_path):
    from train.fedsac import config_from_args, parse_args

    path = tmp_path / "mine.toml"
    path.write_text("n_envs = 64\ntwin_fraction = 0.25\ntracking_weight = 3\n[sac]\nbatch_size = 32\n")
    config = config_from_args(parse_args(["--config", str(path)]))
    assert (config.n_envs, config.twin_fraction, config.sac.batch_size) == (64, 0.25, 32)
    assert config.tracking_weight == 3.0 and isinstance(config.tracking_weight, float)
    assert config.observation_scaling == "band" and config.total_env_steps == 150_000  # the robust preset's
    paper = config_from_args(parse_args(["--config", str(path), "--preset", "paper"]))
    assert paper.observation_scaling == "running" and paper.n_envs == 64
    assert config_from_args(parse_args(["--config", str(path), "--mode", "decentralized"])).twin_fraction == 1.0
    assert config_from_args(parse_args(["--config", str(path), "--n-envs", "16"])).n_envs == 16


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('colour = "blue"', "field 'colour', value 'blue': not an option of TrainConfig"),
        ('n_envs = "many"', "field 'n_envs', value 'many': must be an integer"),
        ("randomize = 1", "field 'randomize', value 1: must be true or false"),
        ("twin_fraction = 1.5", "field 'twin_fraction', value 1.5: must be in [0, 1]"),
        ('aggregator = "bulyan"', "field 'aggregator', value 'bulyan': must be one of"),
        ("[sac]\ngamma = 0.9", "field 'sac.gamma', value 0.9: not an option of TrainConfig"),
        ("n_envs = [", "field '(toml)'"),
    ],
)
def test_a_bad_config_file_gets_one_line_naming_the_file_key_and_value(text, message, tmp_path, capsys):
    from train.fedsac import main

    path = tmp_path / "mine.toml"
    path.write_text(text + "\n")
    assert main(["--config", str(path), "--out", str(tmp_path / "run")]) == 2
    assert _one_line_error(capsys).startswith(f"error: {path}, {message}")
    missing = tmp_path / "none.toml"
    assert main(["--config", str(missing), "--out", str(tmp_path / "run")]) == 2
    assert _one_line_error(capsys) == f"error: --config {missing}: cannot read the file (No such file or directory)"
    assert not (tmp_path / "run").exists()


def test_the_help_is_one_paragraph_and_the_grouped_options():
    from train.fedsac import build_parser

    text = build_parser().format_help()
    usage, description, *sections = text.split("\n\n")
    assert usage.startswith("usage: python -m train.fedsac") and "--resume" in description
    titles = [section.splitlines()[0] for section in sections]
    assert titles == [
        "options:",
        "run:",
        "method:",
        "environment:",
        "SAC:",
        "robustness:",
        "privacy:",
        "messages:",
        "vertical critic:",
    ]
    assert "--twin-fraction X" in sections[2] and "--batch-size N" in sections[4]


def test_a_reward_margin_narrows_the_training_band_and_one_the_reward_cannot_feel_is_refused(
    islanded_case, tmp_path, capsys
):
    import jax.numpy as jnp

    from jaxmg.rl.trainer import TrainConfig, make_trainer
    from train.fedsac import main

    trainer, params = make_trainer(islanded_case, TrainConfig(reward_margin=0.002))  # the paper's reward
    narrowed = trainer.training_params(params)
    assert float(narrowed.band) == pytest.approx(float(params.band) - 0.002)
    env = trainer.env
    within = jnp.broadcast_to(params.v_steady, (env.n_agents, env.max_inverters_per_agent, 3)) * 1.009
    idle, attacked = jnp.zeros(env.n_agents), jnp.asarray(True)
    assert np.all(np.asarray(env.reward(within, idle, attacked, params)) == 0)  # inside the case's band
    assert np.all(np.asarray(env.reward(within, idle, attacked, narrowed)) < 0)  # outside the training band
    # The default preset's reward tracks the voltage inside the band at the voltage weight: no band enters it.
    assert main(["--reward-margin", "0.002", "--out", str(tmp_path / "run")]) == 2
    assert _one_line_error(capsys) == (
        "error: --reward-margin 0.002 changes nothing with --tracking-weight 10.0, the case's voltage weight: the "
        "reward is then the same inside the band and outside it"
    )
    assert not (tmp_path / "run").exists()
