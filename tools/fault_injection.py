"""Fault injection for training runs: kill them, fill their disk, start two into one folder, damage their
checkpoints, and count what happens next.

    python tools/fault_injection.py [--trials 20] [--kinds sigkill,disk_full,...] [--out faults/] [--seed 0]

A short training run (``TINY``: 40 iterations, a checkpoint every 10) is first trained uninterrupted, once
per seed used; then every trial of every kind hurts a run of its own:

- ``sigkill``: SIGKILL at a random moment of the run, or (every other trial) the moment a checkpoint is being
  written (its temporary folder, or a step without its checksums yet, is on disk);
- ``disk_full``: the run's folder on a tmpfs of random size, from too small for the first checkpoint to
  large enough for all (needs the right to mount, i.e. root; else the kind is reported as not run);
- ``concurrent``: two runs of different seeds started together into one folder;
- ``truncated_array``, ``truncated_metadata``, ``missing_file``: a finished run's newest checkpoint with one
  array file cut short, one metadata file cut short, or one file deleted (chosen at random).

After each, the run is resumed (``train.fedsac --resume``, on a disk with room), or for the damaged kinds
also read for evaluation (``jaxmg.runs.trained.load_trained``), and the trial is counted as one of:

- **resumed exactly**: the run finished, and its final train state equals the uninterrupted run's bit for bit
  (every array) and its ``progress.csv`` equals it but for the wall-clock column;
- **refused in one line**: a command ended with exactly one ``error:`` line, no traceback, and nothing
  intact was lost (a refusal while an intact checkpoint existed counts as a lost run, below);
- **anything else**: with the evidence (a differing state, a traceback, a temporary file left behind).

A run is **lost** when an intact checkpoint (one with its checksums) existed after the fault and the run
could not be resumed from one. Writes ``faults.json`` and ``faults.md`` (the table) to ``--out``.
"""

from __future__ import annotations

import contextlib
import csv
import io
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
# The runs compile the same programs: one persistent cache serves them all (and this process).
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(ROOT / ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from jaxmg import cli, outputs  # noqa: E402
from jaxmg.runs import checkpoint as ckpt  # noqa: E402

TINY = ["--n-envs", "4", "--total-steps", "160", "--random-steps", "40", "--chunk", "5"]
TINY += ["--checkpoint-every", "10", "--batch-size", "16", "--buffer-size", "200", "--quiet"]
FINAL = 40  # TINY's last iteration
KINDS = ("sigkill", "disk_full", "concurrent", "truncated_array", "truncated_metadata", "missing_file")
RESUMED, REFUSED, OTHER = "resumed exactly", "refused in one line", "anything else"


def train_command(out: Path, seed: int) -> list[str]:
    return [sys.executable, "-m", "train.fedsac", *TINY, "--seed", str(seed), "--out", str(out)]


def start(out: Path, seed: int) -> subprocess.Popen:
    return subprocess.Popen(
        train_command(out, seed), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )


def one_line_refusal(returncode: int, stderr: str) -> bool:
    """Whether a command ended as a refusal should: exit 1 or 2, exactly one ``error:`` line, no traceback."""
    lines = [line for line in stderr.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("error: ")]
    return returncode in (1, 2) and len(errors) == 1 and not any("Traceback" in line for line in lines)


def resume(out: Path) -> tuple[int, str]:
    """``train.fedsac --resume`` on ``out``, in this process (its compiled programs serve every trial)."""
    from train.fedsac import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main([*TINY, "--out", str(out), "--resume"])
    return code, err.getvalue()


def leftovers(folder: Path) -> list[str]:
    """Temporary files and folders that a write left behind in a run folder."""
    return sorted(
        str(p.relative_to(folder))
        for p in folder.rglob("*")
        if p.name.endswith(outputs.TEMPORARY_SUFFIX) or "orbax-checkpoint-tmp" in p.name
    )


def has_intact(folder: Path) -> bool:
    """Whether some checkpoint of ``folder`` has all its files as its checksums say (read independently of the
    command under test's choice)."""
    steps = [p for p in (folder / "checkpoints").glob("*") if p.name.isdigit()] if folder.is_dir() else []
    return any(ckpt.damage(folder, int(p.name)) is None for p in steps if (p / ckpt.CHECKSUMS).is_file())


class Reference:
    """The uninterrupted runs, one per seed, and a reader of any run's final train state."""

    def __init__(self, work: Path, seeds: Sequence[int]):
        self.folders: dict[int, Path] = {}
        self.seconds = 0.0
        for seed in seeds:
            folder = work / f"reference_{seed}"
            tick = time.perf_counter()
            done = subprocess.run(train_command(folder, seed), cwd=ROOT, capture_output=True, text=True)
            if done.returncode != 0:
                raise RuntimeError(f"the uninterrupted run failed: {done.stderr[-2000:]}")
            self.seconds = max(self.seconds, time.perf_counter() - tick)
            self.folders[seed] = folder
        self._template = None
        self._states = {seed: self.state(folder) for seed, folder in self.folders.items()}

    def state(self, folder: Path) -> list[np.ndarray]:
        from jaxmg.rl.trainer import make_trainer

        _, record = ckpt.latest_record(folder, note=lambda _: None)
        if self._template is None:
            config = ckpt.config_from_json(record["config"])
            trainer, params = make_trainer(ckpt.recorded_case(record, folder), config)
            self._template = trainer.init(jax.random.key(0), params)
        state = ckpt.restore(folder, FINAL, self._template)
        return [
            np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
            for x in jax.tree_util.tree_leaves(state)
        ]

    def differences(self, folder: Path, seed: int) -> str | None:
        """None if ``folder``'s finished run is the uninterrupted run of ``seed`` bit for bit, else what differs."""
        step, _ = ckpt.latest_record(folder, note=lambda _: None)
        if step != FINAL:
            return f"its newest checkpoint is {step}, not {FINAL}"
        differing = sum(not np.array_equal(a, b) for a, b in zip(self.state(folder), self._states[seed], strict=True))
        if differing:
            return f"{differing} arrays of the final state differ"
        if _log(folder) != _log(self.folders[seed]):
            return "progress.csv differs (wall-clock aside)"
        return None


def _log(folder: Path) -> list[dict[str, str]]:
    with (folder / "progress.csv").open(newline="") as handle:
        return [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(handle)]


def judge_resume(reference: Reference, folder: Path, seed: int, intact_before: bool) -> tuple[str, str]:
    """Resume ``folder`` and judge it: the outcome and its evidence."""
    code, err = resume(folder)
    left = leftovers(folder)
    if left:
        return OTHER, f"temporaries left: {left[:3]}"
    if code == 0:
        why = reference.differences(folder, seed)
        return (RESUMED, err.strip()[:200]) if why is None else (OTHER, why)
    if one_line_refusal(code, err):
        if intact_before:
            return OTHER, f"lost: an intact checkpoint existed, yet {err.strip()[:200]}"
        return REFUSED, err.strip()[:200]
    return OTHER, f"exit {code}: {err.strip()[-300:]}"


# --- the kinds ----------------------------------------------------------------------------------------------


def trial_sigkill(reference: Reference, work: Path, rng: random.Random, k: int) -> tuple[str, str]:
    folder = work / f"sigkill_{k}"
    process = start(folder, 0)
    deadline = time.monotonic() + reference.seconds * rng.uniform(0.3, 1.0)
    inside_save = k % 2 == 1
    saves = rng.randint(1, FINAL // 10 - 1)
    while process.poll() is None and time.monotonic() < deadline + (60 if inside_save else 0):
        if inside_save:
            steps = list((folder / "checkpoints").glob("*")) if (folder / "checkpoints").is_dir() else []
            writing = [p for p in steps if "tmp" in p.name or (p.name.isdigit() and not (p / ckpt.CHECKSUMS).exists())]
            if writing and len([p for p in steps if p.name.isdigit()]) >= saves - 1:
                break
        elif time.monotonic() >= deadline:
            break
        time.sleep(0.002)
    process.send_signal(signal.SIGKILL)
    process.wait()
    moment = "inside a checkpoint write" if inside_save else "at a random moment"
    outcome, evidence = judge_resume(reference, folder, 0, has_intact(folder))
    return outcome, f"{moment}: {evidence}"


def trial_disk_full(reference: Reference, work: Path, rng: random.Random, k: int) -> tuple[str, str]:
    size = sum(p.stat().st_size for p in reference.folders[0].rglob("*") if p.is_file())
    kilobytes = int(size * rng.uniform(0.3, 1.3) / 1024) + 64
    mount = Path(tempfile.mkdtemp(prefix="jaxmg_full_"))
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={kilobytes}k", "tmpfs", str(mount)])
    if mounted.returncode != 0:
        mount.rmdir()
        raise PermissionError("cannot mount a tmpfs (not root)")
    try:
        folder = mount / "run"
        done = subprocess.run(train_command(folder, 0), cwd=ROOT, capture_output=True, text=True)
        if done.returncode == 0:
            copy = work / f"disk_full_{k}"
            shutil.copytree(folder, copy, symlinks=True)
            why = reference.differences(copy, 0)
            return (RESUMED, f"{kilobytes} kB: room enough") if why is None else (OTHER, why)
        if not one_line_refusal(done.returncode, done.stderr):
            return OTHER, f"{kilobytes} kB, exit {done.returncode}: {done.stderr.strip()[-300:]}"
        left = leftovers(folder)
        if left:
            return OTHER, f"{kilobytes} kB: temporaries left: {left[:3]}"
        copy = work / f"disk_full_{k}"
        shutil.copytree(folder, copy, symlinks=True)  # room again: the folder moved to a disk with space
    finally:
        subprocess.run(["umount", str(mount)], check=False)
        mount.rmdir()
    message = done.stderr.strip().splitlines()[-1][:160]
    outcome, evidence = judge_resume(reference, copy, 0, has_intact(copy))
    return outcome, f"{kilobytes} kB: {message} -> {evidence}"


def trial_concurrent(reference: Reference, work: Path, rng: random.Random, k: int) -> tuple[str, str]:
    folder = work / f"concurrent_{k}"
    first, second = rng.sample([0, 1], 2)
    processes = {first: start(folder, first)}
    time.sleep(rng.uniform(0.0, 0.5))
    processes[second] = start(folder, second)
    finished = {seed: (p.wait(), p.stderr.read() if p.stderr else "") for seed, p in processes.items()}
    winners = [seed for seed, (code, _) in finished.items() if code == 0]
    losers = [seed for seed, (code, _) in finished.items() if code != 0]
    if len(winners) != 1 or not all(one_line_refusal(*finished[seed]) for seed in losers):
        return OTHER, f"exits {[finished[s][0] for s in (first, second)]}: {[finished[s][1][-200:] for s in losers]}"
    why = reference.differences(folder, winners[0])
    if why is not None:
        return OTHER, f"the winner (seed {winners[0]}): {why}"
    return RESUMED, f"seed {winners[0]} ran; seed {losers[0]}: {finished[losers[0]][1].strip()[:160]}"


def trial_damaged(kind: str) -> Callable[[Reference, Path, random.Random, int], tuple[str, str]]:
    def trial(reference: Reference, work: Path, rng: random.Random, k: int) -> tuple[str, str]:
        folder = work / f"{kind}_{k}"
        shutil.copytree(reference.folders[0], folder, symlinks=True)
        newest = folder / "checkpoints" / str(FINAL)
        files = sorted(p for p in newest.rglob("*") if p.is_file())
        arrays = [p for p in files if p.parent.name == "d"]
        if kind == "truncated_array":
            target = rng.choice(arrays)
        elif kind == "truncated_metadata":
            target = rng.choice([p for p in files if p not in arrays])
        else:
            target = rng.choice(files)
        size = target.stat().st_size
        if kind == "missing_file":
            target.unlink()
            done = f"deleted {target.relative_to(newest)}"
        else:
            cut = rng.randrange(0, max(size, 1))
            os.truncate(target, cut)
            done = f"cut {target.relative_to(newest)} to {cut} of {size} bytes"
        evaluation = _evaluation_reads(folder)
        if evaluation is not None:
            return OTHER, f"{done}: evaluation: {evaluation}"
        outcome, evidence = judge_resume(reference, folder, 0, True)
        return outcome, f"{done}: {evidence}"

    return trial


def _evaluation_reads(folder: Path) -> str | None:
    """None if evaluation reads the newest intact checkpoint of a run whose newest one is damaged, saying so."""
    from jaxmg.runs.trained import load_trained

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            load_trained(folder)
        except Exception as error:
            return f"failed: {error}"
    note = err.getvalue().strip()
    if not note.startswith("note: ") or f"checkpoint {FINAL} is damaged" not in note:
        return f"no note of the damage ({note[:200]!r})"
    return None


TRIALS: dict[str, Callable[[Reference, Path, random.Random, int], tuple[str, str]]] = {
    "sigkill": trial_sigkill,
    "disk_full": trial_disk_full,
    "concurrent": trial_concurrent,
    "truncated_array": trial_damaged("truncated_array"),
    "truncated_metadata": trial_damaged("truncated_metadata"),
    "missing_file": trial_damaged("missing_file"),
}


def run_trials(kinds: Sequence[str], trials: int, seed: int, work: Path, progress: Callable[[str], None]) -> dict:
    """Every trial of every kind in ``work``; the report: per kind the outcomes' counts and every trial's."""
    tick = time.perf_counter()
    reference = Reference(work, [0, 1] if "concurrent" in kinds else [0])
    progress(f"uninterrupted runs: {reference.seconds:.1f} s each")
    report: dict = {"trials_per_kind": trials, "seed": seed, "flags": TINY, "kinds": {}}
    for kind in kinds:
        rng = random.Random(f"{seed}/{kind}")
        rows = []
        for k in range(trials):
            try:
                outcome, evidence = TRIALS[kind](reference, work, rng, k)
            except PermissionError as error:
                report["kinds"][kind] = {"not run": str(error)}
                progress(f"{kind}: not run ({error})")
                break
            rows.append({"outcome": outcome, "evidence": evidence})
            progress(f"{kind} {k + 1}/{trials}: {outcome}: {evidence[:140]}")
        else:
            counts = Counter(row["outcome"] for row in rows)
            lost = sum(row["evidence"].startswith("lost") for row in rows)
            report["kinds"][kind] = {"counts": {o: counts.get(o, 0) for o in (RESUMED, REFUSED, OTHER)}}
            report["kinds"][kind] |= {"lost": lost, "trials": rows}
    report["wall_s"] = round(time.perf_counter() - tick, 1)
    return report


def markdown(report: dict) -> str:
    lines = ["| kind | trials | resumed exactly | refused in one line | anything else | runs lost |", "|---" * 6 + "|"]
    for kind, row in report["kinds"].items():
        if "not run" in row:
            lines.append(f"| {kind} | 0 | - | - | - | not run: {row['not run']} |")
            continue
        c = row["counts"]
        lines.append(f"| {kind} | {len(row['trials'])} | {c[RESUMED]} | {c[REFUSED]} | {c[OTHER]} | {row['lost']} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = cli.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=cli.positive_int, default=20, help="trials per kind (default 20)")
    parser.add_argument("--kinds", type=cli.name_list(KINDS, "kind"), default=KINDS, help="comma-separated kinds")
    parser.add_argument("--seed", type=int, default=0, help="the trials' random seed (default 0)")
    parser.add_argument("--out", type=Path, default=Path("faults"), help="report folder (default faults/)")

    def body() -> int:
        args = parser.parse_args(argv)
        out = cli.output_folder(args.out, "--out")
        with tempfile.TemporaryDirectory(prefix="jaxmg_faults_") as work:
            report = run_trials(args.kinds, args.trials, args.seed, Path(work), lambda line: print(line, flush=True))
        outputs.write_json(out / "faults.json", report)
        outputs.write_text(out / "faults.md", markdown(report))
        print(markdown(report))
        return 0

    return cli.run(body)


if __name__ == "__main__":
    sys.exit(main())
