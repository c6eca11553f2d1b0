"""A Gymnasium user's loop on jaxmg's vector environment: NumPy in, NumPy out, one compiled JAX program.

    python examples/gymnasium_vector.py [--copies 256] [--episodes 2]

Each owner runs a proportional correction of its own GFM bus's voltage (a stand-in for a torch or NumPy
learner's policy); the loop prints the env-steps per second and the mean episode return.
"""

import argparse
import time

import gymnasium
import numpy as np

import jaxmg.env.wrappers.gymnasium as registration  # importing it registers the "jaxmg/..." ids

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--copies", type=int, default=256, help="environment copies (default 256)")
parser.add_argument("--episodes", type=int, default=2, help="episodes per copy (default 2)")
parser.add_argument("--case", default="ieee123_3mg", choices=sorted(registration.CASE_IDS), help="the case")
args = parser.parse_args()

start = time.perf_counter()
envs = gymnasium.make_vec(registration.CASE_IDS[args.case], args.copies, vectorization_mode="vector_entry_point")
observations, _ = envs.reset(seed=0)
n_agents = envs.single_action_space.shape[0]
width = observations.shape[1] // n_agents  # one owner's observation: its GFM bus's three phases first
print(f"{args.copies} copies of {args.case} ready in {time.perf_counter() - start:.1f} s")

returns, episode_return, steps, start = [], np.zeros(args.copies), 0, time.perf_counter()
while len(returns) < args.episodes * args.copies:
    gfm_bus = observations.reshape(args.copies, n_agents, width)[:, :, :3].mean(axis=-1)
    actions = np.clip(20.0 * (1.0 - gfm_bus), -1.0, 1.0).astype(np.float32)  # 1 % low -> a 20 % correction
    observations, rewards, terminated, truncated, _ = envs.step(actions)
    episode_return += rewards
    steps += args.copies
    for k in np.flatnonzero(terminated | truncated):
        returns.append(episode_return[k])
        episode_return[k] = 0.0
seconds = time.perf_counter() - start
print(f"{steps} env-steps in {seconds:.1f} s: {steps / seconds:.0f} env-steps/s; mean return {np.mean(returns):.2f}")
envs.close()
