"""Wall time of writing one iteration's episodes as SB3 monitor rows (``common.monitor_rows.record_monitor_rows``).

A 5LR-sized batch (K x n = 10 x 25 = 250 episodes, with ``is_success``) is written into a fresh
``0.monitor.csv`` ``--repeats`` times; the median and minimum are printed, and the median's share of an
iteration of ``--iteration-s`` seconds (default 2.85 s, the 5LR iteration of the README's table).

Run: ``python benchmarks/monitor_rows.py [--episodes 250] [--repeats 50] [--iteration-s 2.85]``
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_diskill_envs  # noqa: F401  (registers the diskill/ envs)
from sb3_diskill.common.monitor_rows import episode_monitor, record_monitor_rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=250, help="episodes per batch (one iteration)")
    parser.add_argument("--repeats", type=int, default=50, help="batches written")
    parser.add_argument("--iteration-s", type=float, default=2.85, help="iteration time the share is taken of")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    returns = rng.normal(size=args.episodes)  # (M,)
    infos = {"success": rng.random(args.episodes) < 0.5, "trajectory_length": np.full(args.episodes, 500)}
    with tempfile.TemporaryDirectory() as folder:
        env = DummyVecEnv(
            [lambda: Monitor(gym.make("diskill/MultimodalBandit-v0"), str(Path(folder) / "0"), ("is_success",))]
        )
        monitor = episode_monitor(env, "benchmark")
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            record_monitor_rows(monitor, returns, infos)
            times.append(time.perf_counter() - start)
        env.close()
    median, best = float(np.median(times)), float(np.min(times))
    print(
        f"{args.episodes} episodes per batch, {args.repeats} batches: median {1e3 * median:.2f} ms, min "
        f"{1e3 * best:.2f} ms; {100 * median / args.iteration_s:.3f}% of a {args.iteration_s} s iteration"
    )


if __name__ == "__main__":
    main()
