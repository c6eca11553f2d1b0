"""Train the microgrid agents with FedSAC (or decentralized / centralized SAC) on the JAX environment.

    python -m train.fedsac --n-envs 256 [--mode fed|decentralized|centralized] [--total-steps N]
                           [--seed S] [--out ckpt/] [--resume]

The collect + update loop runs ``--chunk`` iterations per jitted call (one iteration = one step of every
environment + ``--updates-per-iteration`` gradient steps of every agent). After each chunk it logs the
agents' mean episode returns and losses to ``OUT/progress.csv`` and to TensorBoard (``OUT/tb``), and every
``--checkpoint-every`` iterations it saves the whole train state (orbax, ``OUT/checkpoints``). ``--resume``
continues the newest complete checkpoint in ``OUT`` exactly as the uninterrupted run would have; its
configuration comes from the checkpoint.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import flax
import jax
import numpy as np
import optax
from tqdm import tqdm

from jaxmg.env.environment import make
from jaxmg.errors import DataError
from jaxmg.grid.case import load_case
from jaxmg.rl.sac import SACConfig
from jaxmg.rl.trainer import MODES, IterationMetrics, TrainConfig, Trainer
from train import checkpoint as ckpt

CSV_FIELDS = ["iteration", "env_steps", "updates", "wall_s", "episodes"]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--case", default="ieee123_3mg")
    parser.add_argument("--n-envs", type=int, default=256, help="environments stepped together (default 256)")
    parser.add_argument("--mode", choices=MODES, default="fed")
    parser.add_argument("--total-steps", type=int, default=1_000_000, help="env-steps over all environments")
    parser.add_argument("--updates-per-iteration", type=int, default=4, help="gradient steps per iteration")
    parser.add_argument("--random-steps", type=int, default=10_240, help="env-steps of uniform random actions first")
    parser.add_argument("--buffer-size", type=int, default=1_000_000)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--learning-rate", type=float, default=3e-4)
    parser.add_argument("--initial-alpha", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("ckpt"), help="output folder (default ckpt/)")
    parser.add_argument("--resume", action="store_true", help="continue the newest checkpoint in --out")
    parser.add_argument("--chunk", type=int, default=50, help="iterations per jitted call and log row")
    parser.add_argument("--checkpoint-every", type=int, default=500, help="iterations between checkpoints")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser.parse_args(argv)


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    return TrainConfig(
        mode=args.mode,
        n_envs=args.n_envs,
        total_env_steps=args.total_steps,
        updates_per_iteration=args.updates_per_iteration,
        random_env_steps=args.random_steps,
        buffer_size=args.buffer_size,
        sac=SACConfig(batch_size=args.batch_size, learning_rate=args.learning_rate, initial_alpha=args.initial_alpha),
    )


def log_row(metrics: IterationMetrics, names: list[str]) -> dict[str, float]:
    finished = np.asarray(metrics.finished_return).sum(axis=0)
    episodes = float(np.asarray(metrics.finished_episodes).sum())
    row = {"episodes": episodes}
    for k, name in enumerate(names):
        row[f"return_{name}"] = float(finished[k] / episodes) if episodes else float("nan")
        row[f"critic_loss_{name}"] = float(np.asarray(metrics.critic_loss)[-1, k])
        row[f"alpha_{name}"] = float(np.asarray(metrics.alpha)[-1, k])
    return row


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    out: Path = args.out
    try:
        case = load_case(args.case)
    except DataError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    start_step = None
    try:
        if args.resume:
            start_step, record = ckpt.latest_record(out)
            ckpt.check_record(record, case, out)
            config = ckpt.config_from_json(record["config"])
            seed = record["seed"]
        else:
            if (out / "checkpoints").exists() and any((out / "checkpoints").iterdir()):
                raise ckpt.CheckpointError(f"{out} already holds checkpoints: pass --resume or another --out")
            config, seed = config_from_args(args), args.seed
    except (ckpt.CheckpointError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    env, params = make(case)
    trainer = Trainer(env, config)
    names = list(env.microgrid_names) if trainer.n_learners > 1 else ["central"]
    state = trainer.init(jax.random.PRNGKey(seed), params)
    if start_step is not None:
        try:
            state = ckpt.restore(out, start_step, state)
        except ckpt.CheckpointError as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
    out.mkdir(parents=True, exist_ok=True)
    record = {
        "case": case.name,
        "case_fingerprint": ckpt.case_fingerprint(case),
        "config": ckpt.config_to_json(config),
        "seed": seed,
        "git_revision": ckpt.git_revision(),
        "versions": {"jax": jax.__version__, "flax": flax.__version__, "optax": optax.__version__},
    }
    ckpt.write_json(out / "run.json", record)
    checkpoints = ckpt.manager(out)

    from tensorboardX import SummaryWriter

    first = int(state.iteration)
    rows = _read_rows(out / "progress.csv", until=first)
    wall = rows[-1]["wall_s"] if rows else 0.0
    writer = SummaryWriter(str(out / "tb"), purge_step=first if first else None)
    fields = CSV_FIELDS + [f"{kind}_{n}" for n in names for kind in ("return", "critic_loss", "alpha")]
    run = jax.jit(trainer.run, static_argnums=2, donate_argnums=0)
    total = config.iterations
    with (
        (out / "progress.csv").open("w", newline="") as handle,
        tqdm(
            total=total, initial=first, unit="it", disable=args.quiet, desc=f"{config.mode} x{config.n_envs} envs"
        ) as bar,
    ):
        table = csv.DictWriter(handle, fieldnames=fields)
        table.writeheader()
        table.writerows([{k: r[k] for k in fields} for r in rows])
        iteration = first
        while iteration < total:
            n = min(args.chunk, total - iteration, args.checkpoint_every - iteration % args.checkpoint_every)
            tick = time.perf_counter()
            state, metrics = run(state, params, n)
            iteration = int(state.iteration)
            wall += time.perf_counter() - tick
            row = {
                "iteration": iteration,
                "env_steps": iteration * config.n_envs,
                "updates": int(state.updates),
                "wall_s": round(wall, 3),
                **log_row(metrics, names),
            }
            table.writerow(row)
            handle.flush()
            for key, value in row.items():
                if key not in ("iteration", "episodes") and np.isfinite(value):
                    writer.add_scalar(
                        key.replace("_", "/", 1) if key.startswith(("return", "critic", "alpha")) else key,
                        value,
                        iteration,
                    )
            bar.update(n)
            bar.set_postfix({f"R {n_}": f"{row[f'return_{n_}']:.2f}" for n_ in names})
            if iteration % args.checkpoint_every == 0 or iteration == total:
                ckpt.save(checkpoints, state, {**record, "iteration": iteration})
    writer.close()
    checkpoints.close()
    print(
        f"trained {total} iterations ({total * config.n_envs} env-steps, {int(state.updates)} updates per agent)"
        f" in {wall:.0f} s of compute; checkpoint {out / 'checkpoints'}"
    )
    return 0


def _read_rows(path: Path, until: int) -> list[dict[str, float]]:
    """The log rows of a resumed run up to its checkpoint (rows written after it are dropped)."""
    if until == 0 or not path.is_file():
        return []
    with path.open() as handle:
        rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(handle)]
    return [r for r in rows if r["iteration"] <= until]


if __name__ == "__main__":
    sys.exit(main())
