"""Outputs that are never lost (``jaxmg.outputs``): one owner per folder, whole files or none."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from jaxmg import cli, outputs
from jaxmg.errors import UsageError

pytestmark = pytest.mark.unit

HOLDER = """
import sys, time
from pathlib import Path
from jaxmg import outputs
outputs.claim(Path(sys.argv[1]), "--out")
print("claimed", flush=True)
time.sleep(60)
"""


def _holder(folder: Path) -> subprocess.Popen:
    process = subprocess.Popen([sys.executable, "-c", HOLDER, str(folder)], stdout=subprocess.PIPE, text=True)
    assert process.stdout is not None and process.stdout.readline().strip() == "claimed"
    return process


def test_a_second_owner_is_refused_naming_the_holder_and_a_killed_owners_lock_is_taken_over(tmp_path, capsys):
    process = _holder(tmp_path)
    try:
        with pytest.raises(UsageError) as refused:
            outputs.claim(tmp_path, "--out")
        message = str(refused.value)
        assert message.startswith(f"--out {tmp_path}: in use by PID {process.pid} on host ")
        assert "\n" not in message and "choose another --out" in message
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    # The kernel dropped the lock with the process; the file still names it: a stale lock, taken over.
    assert json.loads((tmp_path / outputs.LOCK_NAME).read_text())["pid"] == process.pid
    outputs.claim(tmp_path, "--out")
    try:
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"note: --out {tmp_path}: a stale lock of PID {process.pid} on host ")
        assert err.endswith("which is no longer running: taking the folder over")
        assert json.loads((tmp_path / outputs.LOCK_NAME).read_text())["pid"] == os.getpid()
        outputs.claim(tmp_path, "--out")  # this process again: a no-op
    finally:
        outputs.release(tmp_path)
    assert (tmp_path / outputs.LOCK_NAME).read_text() == ""  # released: no stale note next time
    outputs.claim(tmp_path, "--out")
    outputs.release(tmp_path)
    assert capsys.readouterr().err == ""


def test_a_command_releases_the_folders_it_claimed_even_when_it_fails(tmp_path):
    def body() -> int:
        cli.output_folder(tmp_path / "out", "--out")
        raise UsageError("--x: bad")

    assert cli.run(body) == cli.EXIT_BAD_INPUT
    assert tmp_path.resolve() / "out" not in outputs.held()
    # Another process can take it at once.
    process = _holder(tmp_path / "out")
    process.kill()
    process.wait()


def test_an_output_file_does_not_claim_its_folder(tmp_path):
    cli.output_file(tmp_path / "plots" / "x.png", "--plot")
    assert not (tmp_path / "plots" / outputs.LOCK_NAME).exists()


def test_an_output_file_that_cannot_be_written_is_refused_before_the_work_and_a_writable_one_leaves_nothing(
    tmp_path,
):
    with pytest.raises(UsageError) as refused:
        cli.writable_output_file(Path("/proc/x.png"), "--plot")
    assert str(refused.value) == "--plot /proc/x.png: cannot write a file in /proc (No such file or directory)"
    with pytest.raises(UsageError, match=r"^--dss-out /proc/x.dss: cannot write a file in /proc \("):
        cli.check_output_file(Path("/proc/x.dss"), "--dss-out")
    assert cli.writable_output_file(tmp_path / "plots" / "x.png", "--plot") == tmp_path / "plots" / "x.png"
    assert list((tmp_path / "plots").iterdir()) == []  # the probe is gone, nothing was claimed
    cli.check_output_file(tmp_path / "x.png", "--plot")
    cli.check_output_file(tmp_path / "new" / "x.png", "--plot")  # a folder still to be made: not created
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plots"]


def test_an_atomic_write_that_fails_leaves_the_previous_file_and_no_temporary(tmp_path):
    path = tmp_path / "report.json"
    outputs.write_json(path, {"a": 1})
    with pytest.raises(RuntimeError), outputs.atomic(path) as temporary:
        temporary.write_text("half")
        raise RuntimeError("killed")
    assert json.loads(path.read_text()) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]


def test_a_write_refused_by_the_system_is_one_line_naming_the_path(tmp_path):
    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(outputs.OutputError) as failed:
        outputs.write_text(tmp_path / "file" / "x.md", "new")
    assert (
        str(failed.value) == f"cannot write {tmp_path / 'file' / 'x.md'} (Not a directory); nothing of it was written"
    )


def test_a_full_disk_is_named_as_such(tmp_path):
    error = OSError(28, "No space left on device", str(tmp_path / "x"))
    assert outputs.describe_os_error(error) == "the disk is full"

    def body() -> int:
        raise error

    assert cli.run(body) == cli.EXIT_RUN_FAILED


def test_a_figure_is_written_whole_in_its_suffix_format(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1])
    outputs.save_figure(fig, tmp_path / "a.png")
    plt.close(fig)
    assert (tmp_path / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ["a.png"]


def test_the_commands_write_their_files_whole_through_jaxmg_outputs():
    """No figure, report, table or array of a command is written in place: each goes through
    :func:`jaxmg.outputs.atomic` (its ``temporary``), so a stopped command leaves no half of one. Append-only logs
    (opened with "a") are left out; train/fedsac.py writes through the checkpoint module's own helpers."""
    import re

    root = Path(__file__).resolve().parents[1]
    folders = ["evaluate", "train", "validate", "benchmarks", "jaxmg/federation"]
    files = [p for folder in folders for p in sorted((root / folder).rglob("*.py"))] + [root / "jaxmg/plots.py"]
    in_place = re.compile(
        r"(?<!temporary)(?<!outputs)\.(write_text|write_bytes)\(|\.savefig\(|np\.savez(_compressed)?\((?!\s*handle)"
        r"|json\.dump\(|\bos\.replace\(|\.replace\(path\)|(?<!temporary)\.open\(\"w"
    )
    found = []
    for path in files:
        text = path.read_text()
        if path.name != "fedsac.py":
            lines = [text.count("\n", 0, match.start()) + 1 for match in in_place.finditer(text)]
            found += [f"{path.relative_to(root)}:{line}" for line in lines]
    assert found == []
